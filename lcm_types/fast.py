"""Fast encoders/decoders for the hot-path Cheetah messages.

The twin server publishes about 2000 messages/s (leg_control_data, state_estimator and
leg_control_command at 500 Hz, microstrain at 1 kHz); the generated classes spend most of their
time in attribute handling and ``struct.pack`` on Python floats. These functions write the same
bytes directly: the class's 8-byte packed fingerprint followed by the fields as big-endian
float32 (int64 for the microstrain packet counters), in declaration order, no padding.

Every function produces bytes identical to ``cls.encode()`` of the generated class (tested in
``tests/test_lcm_types.py``). Inputs are numpy arrays or sequences of the right length (1-D, or
any shape with the right number of values, e.g. (4, 3) leg-major, flattened in C order); a wrong
total length raises ``ValueError`` naming the offending field. Values are rounded to float32
exactly as the generated code does; values beyond the float32 range become +-inf here, where the
generated code raises ``OverflowError``.

Implementation choice, measured with ``timeit`` (best of 7 x 20 000 calls, microseconds per call,
CPython 3.11.7, numpy 2.4.6, lcm 1.5.3, Intel Xeon VM, float64 numpy array inputs):

    message                generated  np.concatenate  preallocated  struct.Struct  struct.Struct
                           encode()   .astype('>f4')  '>f4' buffer  .pack(*arrays)  .pack(*tolist())
    leg_control_data          8.2          1.3            1.6            4.2            2.0
    state_estimator           8.4          1.5            1.8            3.6            1.6
    microstrain               5.4          1.2            1.5            2.2            1.2
    leg_control_command      16.1          1.9            2.1            8.2            3.6
    decode_leg_control_command: generated decode() 6.2, np.frombuffer here 2.7

The functions below use ``np.concatenate(...).astype('>f4').tobytes()`` (the "np.concatenate"
column, plus a length check; about 1.3-2.3 us each with the check). With plain Python lists the
generated code takes 3.0-7.9 us and these functions 2.3-5.9 us. At the twin's ~2000 messages/s
that is under 0.5 % of one core. Re-measure with ``python -m lcm_types.fast``.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

from .leg_control_command_lcmt import leg_control_command_lcmt
from .leg_control_data_lcmt import leg_control_data_lcmt
from .microstrain_lcmt import microstrain_lcmt
from .state_estimator_lcmt import state_estimator_lcmt

__all__ = [
    "LEG_CONTROL_COMMAND_FIELDS",
    "LEG_CONTROL_COMMAND_SIZE",
    "LEG_CONTROL_DATA_FIELDS",
    "LEG_CONTROL_DATA_SIZE",
    "MICROSTRAIN_SIZE",
    "STATE_ESTIMATOR_FIELDS",
    "STATE_ESTIMATOR_SIZE",
    "decode_leg_control_command",
    "decode_leg_control_data",
    "decode_state_estimator",
    "encode_leg_control_command",
    "encode_leg_control_data",
    "decode_microstrain",
    "encode_microstrain",
    "encode_microstrain_sample",
    "encode_state_estimator",
]

ArrayLike = np.ndarray | Sequence[float]

_BE_F4 = np.dtype(">f4")

_FP_LEG_CONTROL_DATA: bytes = leg_control_data_lcmt._get_packed_fingerprint()
_FP_LEG_CONTROL_COMMAND: bytes = leg_control_command_lcmt._get_packed_fingerprint()
_FP_STATE_ESTIMATOR: bytes = state_estimator_lcmt._get_packed_fingerprint()
_FP_MICROSTRAIN: bytes = microstrain_lcmt._get_packed_fingerprint()

LEG_CONTROL_DATA_FIELDS: tuple[str, ...] = ("q", "qd", "p", "v", "tau_est")
LEG_CONTROL_COMMAND_FIELDS: tuple[str, ...] = (
    "tau_ff",
    "f_ff",
    "q_des",
    "qd_des",
    "p_des",
    "v_des",
    "kp_cartesian",
    "kd_cartesian",
    "kp_joint",
    "kd_joint",
)
STATE_ESTIMATOR_FIELDS: tuple[str, ...] = ("p", "vWorld", "vBody", "rpy", "omegaBody", "omegaWorld", "quat")

LEG_CONTROL_DATA_SIZE = 8 + 4 * 12 * len(LEG_CONTROL_DATA_FIELDS)  # 248
LEG_CONTROL_COMMAND_SIZE = 8 + 4 * 12 * len(LEG_CONTROL_COMMAND_FIELDS)  # 488
STATE_ESTIMATOR_SIZE = 8 + 4 * (6 * 3 + 4)  # 96
MICROSTRAIN_SIZE = 8 + 4 * 13 + 8 * 2  # 76

_PACKETS = struct.Struct(">qq")
_MICROSTRAIN_FIELDS: tuple[str, ...] = ("quat", "rpy", "omega", "acc")
_SIZES_LEG_DATA = (12,) * 5
_SIZES_LEG_COMMAND = (12,) * 10
_SIZES_STATE_ESTIMATOR = (3, 3, 3, 3, 3, 3, 4)
_SIZES_MICROSTRAIN = (4, 3, 3, 3)


def _field_error(
    names: tuple[str, ...], values: tuple[ArrayLike, ...], sizes: tuple[int, ...], exc: Exception
) -> ValueError:
    """A ValueError naming the first argument that does not hold ``size`` values."""
    for name, value, n in zip(names, values, sizes, strict=True):
        count = int(np.size(value))
        if count != n:
            return ValueError(f"{name}: expected {n} values, got {count} (shape {np.shape(value)})")
    return ValueError(f"bad field sizes: {exc}")


def encode_leg_control_data(
    q: ArrayLike, qd: ArrayLike, p: ArrayLike, v: ArrayLike, tau_est: ArrayLike
) -> bytes:
    """Encoded ``leg_control_data_lcmt`` (248 B); each argument has 12 values (index leg*3 + joint)."""
    values = (q, qd, p, v, tau_est)
    try:
        flat = np.concatenate(values, axis=None)
    except ValueError as exc:
        raise _field_error(LEG_CONTROL_DATA_FIELDS, values, _SIZES_LEG_DATA, exc) from exc
    if flat.size != 60:
        raise _field_error(LEG_CONTROL_DATA_FIELDS, values, _SIZES_LEG_DATA, ValueError(flat.size))
    return _FP_LEG_CONTROL_DATA + flat.astype(_BE_F4).tobytes()


def encode_leg_control_command(
    tau_ff: ArrayLike,
    f_ff: ArrayLike,
    q_des: ArrayLike,
    qd_des: ArrayLike,
    p_des: ArrayLike,
    v_des: ArrayLike,
    kp_cartesian: ArrayLike,
    kd_cartesian: ArrayLike,
    kp_joint: ArrayLike,
    kd_joint: ArrayLike,
) -> bytes:
    """Encoded ``leg_control_command_lcmt`` (488 B); each argument has 12 values (index leg*3 + axis)."""
    values = (tau_ff, f_ff, q_des, qd_des, p_des, v_des, kp_cartesian, kd_cartesian, kp_joint, kd_joint)
    try:
        flat = np.concatenate(values, axis=None)
    except ValueError as exc:
        raise _field_error(LEG_CONTROL_COMMAND_FIELDS, values, _SIZES_LEG_COMMAND, exc) from exc
    if flat.size != 120:
        raise _field_error(LEG_CONTROL_COMMAND_FIELDS, values, _SIZES_LEG_COMMAND, ValueError(flat.size))
    return _FP_LEG_CONTROL_COMMAND + flat.astype(_BE_F4).tobytes()


def encode_state_estimator(
    p: ArrayLike,
    vWorld: ArrayLike,
    vBody: ArrayLike,
    rpy: ArrayLike,
    omegaBody: ArrayLike,
    omegaWorld: ArrayLike,
    quat: ArrayLike,
) -> bytes:
    """Encoded ``state_estimator_lcmt`` (96 B): six 3-vectors and ``quat`` (w, x, y, z)."""
    values = (p, vWorld, vBody, rpy, omegaBody, omegaWorld, quat)
    try:
        flat = np.concatenate(values, axis=None)
    except ValueError as exc:
        raise _field_error(STATE_ESTIMATOR_FIELDS, values, _SIZES_STATE_ESTIMATOR, exc) from exc
    if flat.size != 22 or len(quat) != 4:
        raise _field_error(STATE_ESTIMATOR_FIELDS, values, _SIZES_STATE_ESTIMATOR, ValueError(flat.size))
    return _FP_STATE_ESTIMATOR + flat.astype(_BE_F4).tobytes()


def encode_microstrain(
    quat: ArrayLike,
    rpy: ArrayLike,
    omega: ArrayLike,
    acc: ArrayLike,
    good_packets: int,
    bad_packets: int,
) -> bytes:
    """Encoded ``microstrain_lcmt`` (76 B): ``quat`` (w, x, y, z), ``rpy``, ``omega``, ``acc``, two int64."""
    values = (quat, rpy, omega, acc)
    try:
        flat = np.concatenate(values, axis=None)
    except ValueError as exc:
        raise _field_error(_MICROSTRAIN_FIELDS, values, _SIZES_MICROSTRAIN, exc) from exc
    if flat.size != 13 or len(quat) != 4:
        raise _field_error(_MICROSTRAIN_FIELDS, values, _SIZES_MICROSTRAIN, ValueError(flat.size))
    return encode_microstrain_sample(flat, int(good_packets), int(bad_packets))


def encode_microstrain_sample(sample: np.ndarray, good_packets: int, bad_packets: int) -> bytes:
    """Encoded ``microstrain_lcmt`` from one (13,) sample in message order: quat, rpy, omega, acc.

    The twin's 1 kHz path: one conversion, no concatenation.
    """
    if np.shape(sample) != (13,):
        raise ValueError(f"microstrain sample: expected 13 values (quat, rpy, omega, acc), got {np.shape(sample)}")
    return _FP_MICROSTRAIN + np.asarray(sample).astype(_BE_F4).tobytes() + _PACKETS.pack(good_packets, bad_packets)


def _decode_error(
    data: bytes | bytearray | memoryview, fingerprint: bytes, size: int, name: str
) -> ValueError:
    if len(data) != size:
        return ValueError(f"{name}: expected {size} bytes, got {len(data)}")
    return ValueError(
        f"{name}: bad fingerprint 0x{bytes(data[:8]).hex()} (expected 0x{fingerprint.hex()}); "
        "wrong type or schema on this channel (walk-these-ways types reuse the Cheetah names)"
    )


def decode_leg_control_command(data: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """Decode an encoded ``leg_control_command_lcmt``.

    Returns ``{field: np.float32 array of shape (12,)}`` for the 10 fields (rows of one native-endian
    array). Raises ``ValueError`` if the length is not 488 bytes or the fingerprint does not match.
    """
    if len(data) != LEG_CONTROL_COMMAND_SIZE or data[:8] != _FP_LEG_CONTROL_COMMAND:
        raise _decode_error(
            data, _FP_LEG_CONTROL_COMMAND, LEG_CONTROL_COMMAND_SIZE, "leg_control_command_lcmt"
        )
    rows = np.frombuffer(data, _BE_F4, count=120, offset=8).astype(np.float32).reshape(10, 12)
    return dict(zip(LEG_CONTROL_COMMAND_FIELDS, rows, strict=True))


def decode_leg_control_data(data: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """Decode an encoded ``leg_control_data_lcmt`` into ``{field: np.float32 (12,)}``.

    Raises ``ValueError`` if the length is not 248 bytes or the fingerprint does not match.
    """
    if len(data) != LEG_CONTROL_DATA_SIZE or data[:8] != _FP_LEG_CONTROL_DATA:
        raise _decode_error(data, _FP_LEG_CONTROL_DATA, LEG_CONTROL_DATA_SIZE, "leg_control_data_lcmt")
    rows = np.frombuffer(data, _BE_F4, count=60, offset=8).astype(np.float32).reshape(5, 12)
    return dict(zip(LEG_CONTROL_DATA_FIELDS, rows, strict=True))


def decode_state_estimator(data: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """Decode an encoded ``state_estimator_lcmt`` into ``{field: np.float32 array}`` ((3,), quat (4,)).

    Raises ``ValueError`` if the length is not 96 bytes or the fingerprint does not match.
    """
    if len(data) != STATE_ESTIMATOR_SIZE or data[:8] != _FP_STATE_ESTIMATOR:
        raise _decode_error(data, _FP_STATE_ESTIMATOR, STATE_ESTIMATOR_SIZE, "state_estimator_lcmt")
    flat = np.frombuffer(data, _BE_F4, count=22, offset=8).astype(np.float32)
    out = {name: flat[3 * i : 3 * i + 3] for i, name in enumerate(STATE_ESTIMATOR_FIELDS[:6])}
    out["quat"] = flat[18:22]
    return out


def decode_microstrain(data: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """Decode an encoded ``microstrain_lcmt`` into ``{field: np.float32 array}`` (quat (4,), rpy, omega, acc (3,)).

    The packet counters are left out. Raises ``ValueError`` if the length is not 76 bytes or the fingerprint
    does not match.
    """
    if len(data) != MICROSTRAIN_SIZE or data[:8] != _FP_MICROSTRAIN:
        raise _decode_error(data, _FP_MICROSTRAIN, MICROSTRAIN_SIZE, "microstrain_lcmt")
    flat = np.frombuffer(data, _BE_F4, count=13, offset=8).astype(np.float32)
    return {"quat": flat[0:4], "rpy": flat[4:7], "omega": flat[7:10], "acc": flat[10:13]}


def _benchmark(number: int = 50_000) -> None:  # pragma: no cover - manual tool
    import timeit

    rng = np.random.default_rng(0)
    v12 = [rng.standard_normal(12) for _ in range(10)]
    v3 = [rng.standard_normal(3) for _ in range(6)]
    q4 = rng.standard_normal(4)

    def gen_data() -> bytes:
        m = leg_control_data_lcmt()
        m.q, m.qd, m.p, m.v, m.tau_est = v12[:5]
        return m.encode()

    def gen_se() -> bytes:
        m = state_estimator_lcmt()
        m.p, m.vWorld, m.vBody, m.rpy, m.omegaBody, m.omegaWorld = v3
        m.quat = q4
        return m.encode()

    def gen_ms() -> bytes:
        m = microstrain_lcmt()
        m.quat, m.rpy, m.omega, m.acc = q4, v3[0], v3[1], v3[2]
        m.good_packets, m.bad_packets = 123, 4
        return m.encode()

    def gen_cmd() -> bytes:
        m = leg_control_command_lcmt()
        for name, value in zip(LEG_CONTROL_COMMAND_FIELDS, v12, strict=True):
            setattr(m, name, value)
        return m.encode()

    cmd = gen_cmd()
    cases = [
        ("encode_leg_control_data", gen_data, lambda: encode_leg_control_data(*v12[:5])),
        ("encode_state_estimator", gen_se, lambda: encode_state_estimator(*v3, q4)),
        ("encode_microstrain", gen_ms, lambda: encode_microstrain(q4, v3[0], v3[1], v3[2], 123, 4)),
        ("encode_leg_control_command", gen_cmd, lambda: encode_leg_control_command(*v12)),
        (
            "decode_leg_control_command",
            lambda: leg_control_command_lcmt.decode(cmd),
            lambda: decode_leg_control_command(cmd),
        ),
    ]
    print(f"{'message':28s} {'generated':>10s} {'fast':>10s}   (us per call, {number} calls)")
    for name, slow, fast in cases:
        assert name.startswith("decode") or slow() == fast(), name
        t_slow = timeit.timeit(slow, number=number) / number * 1e6
        t_fast = timeit.timeit(fast, number=number) / number * 1e6
        print(f"{name:28s} {t_slow:10.2f} {t_fast:10.2f}")


if __name__ == "__main__":  # pragma: no cover
    _benchmark()
