"""LCM message types of eat-deploy.

The ``.lcm`` sources live in ``lcm_types/lcm/``; the flat modules next to this file are generated
from them with ``lcm-gen --python`` (``python -m lcm_types.regenerate``) and committed as generated.

* ``ROBOT_TYPES``: the Cheetah-Software types, byte-compatible with the Mini Cheetah
  (same fields, same order, same fingerprints as Cheetah-Software ``lcm-types/``).
* ``PROJECT_TYPES``: eat-deploy's own types (``eat_`` prefix).
* ``TYPES_BY_FINGERPRINT``: 8-byte packed fingerprint (the first 8 bytes of every encoded
  message) -> class, for log tools.

No type declares a ``package``, so every generated module is top-level inside this folder; the
imports below make them available as ``lcm_types.<name>``.
"""

from .cheetah_visualization_lcmt import cheetah_visualization_lcmt
from .eat_guard_status_t import eat_guard_status_t
from .eat_run_cmd_t import eat_run_cmd_t
from .eat_telemetry_t import eat_telemetry_t
from .eat_twin_control_t import eat_twin_control_t
from .eat_twin_status_t import eat_twin_status_t
from .gamepad_lcmt import gamepad_lcmt
from .leg_control_command_lcmt import leg_control_command_lcmt
from .leg_control_data_lcmt import leg_control_data_lcmt
from .microstrain_lcmt import microstrain_lcmt
from .spi_command_t import spi_command_t
from .spi_data_t import spi_data_t
from .state_estimator_lcmt import state_estimator_lcmt

__all__ = [
    "PROJECT_TYPES",
    "ROBOT_TYPES",
    "TYPES_BY_FINGERPRINT",
    "cheetah_visualization_lcmt",
    "eat_guard_status_t",
    "eat_run_cmd_t",
    "eat_telemetry_t",
    "eat_twin_control_t",
    "eat_twin_status_t",
    "gamepad_lcmt",
    "leg_control_command_lcmt",
    "leg_control_data_lcmt",
    "microstrain_lcmt",
    "spi_command_t",
    "spi_data_t",
    "state_estimator_lcmt",
    "type_of",
]

ROBOT_TYPES: dict[str, type] = {
    "leg_control_command_lcmt": leg_control_command_lcmt,
    "leg_control_data_lcmt": leg_control_data_lcmt,
    "state_estimator_lcmt": state_estimator_lcmt,
    "microstrain_lcmt": microstrain_lcmt,
    "gamepad_lcmt": gamepad_lcmt,
    "spi_command_t": spi_command_t,
    "spi_data_t": spi_data_t,
    "cheetah_visualization_lcmt": cheetah_visualization_lcmt,
}

PROJECT_TYPES: dict[str, type] = {
    "eat_telemetry_t": eat_telemetry_t,
    "eat_twin_control_t": eat_twin_control_t,
    "eat_twin_status_t": eat_twin_status_t,
    "eat_run_cmd_t": eat_run_cmd_t,
    "eat_guard_status_t": eat_guard_status_t,
}

TYPES_BY_FINGERPRINT: dict[bytes, type] = {
    cls._get_packed_fingerprint(): cls for cls in (*ROBOT_TYPES.values(), *PROJECT_TYPES.values())
}

if len(TYPES_BY_FINGERPRINT) != len(ROBOT_TYPES) + len(PROJECT_TYPES):  # pragma: no cover
    raise ImportError("lcm_types: two message types share a fingerprint")


def type_of(data: bytes | bytearray | memoryview) -> type | None:
    """The known class whose fingerprint starts ``data`` (an encoded message), or None."""
    return TYPES_BY_FINGERPRINT.get(bytes(data[:8]))
