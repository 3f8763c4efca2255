"""The fault suite (``eat-deploy bench faults``, ``tests/test_faults.py``): faults against the real stack.

Each trial starts, as separate processes over udpm inside the private namespace, a MuJoCo twin, the
guard and a guarded ``run``, lets ``run`` walk, injects one fault, and measures from an independent
listener the time from the fault to the first soft-stop or damping command on ``spi_debug_cmd``, and
whether the twin reports a fall before the soft stop ends in damping (docs/robot.md, "The fault suite").

Modules: :mod:`.wire` (the listener), :mod:`.stack` (starting and stopping the processes),
:mod:`.inject` (the scripted gamepad and the impersonator of ``run``), :mod:`.faults` (the faults and
their pass rules), :mod:`.suite` (trials, their evaluation and the summary).
"""
