"""The onboard policy process: state intake, safety, the 50 Hz controller, telemetry, dashboard.

Used by ``eat-deploy run`` (over LCM, against the robot or the twin server) and by
``eat-deploy demo`` (twin and controller in one process over ``memq://``): the same
:class:`eat_deploy.control.controller.Controller` in both.
"""
