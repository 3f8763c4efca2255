"""``eat-deploy guard``: the process on the robot's computer that alone publishes ``spi_debug_cmd``.

``run`` sends its targets to the guard (``eat_run_cmd``); the guard checks each one and forwards it,
and takes over with the soft stop when ``run`` falls silent, skips a sequence number or sends a bad
command, when the gamepad stream goes stale, or when its own checks of the robot's state trip.
The robot's SPI controller holds the last command forever, so this is what outlives a crashed or
disconnected ``run``.  Modules: :mod:`.modes` (modes and takeover reasons, the status codes),
:mod:`.guard` (the state machine), :mod:`.runner` (its real-time loop).  numpy and lcm only.
"""
