"""LCM message types: wire compatibility with Cheetah-Software, generated code, fast codecs.

Real lcm, no mocks. Only memq:// is used here (never udpm://).
"""

from __future__ import annotations

import random
import struct
from pathlib import Path

import lcm
import numpy as np
import pytest

import lcm_types
from lcm_types import PROJECT_TYPES, ROBOT_TYPES, TYPES_BY_FINGERPRINT, fast
from lcm_types.channels import LEG_DATA
from lcm_types.regenerate import generate

PACKAGE_DIR = Path(lcm_types.__file__).resolve().parent
NON_GENERATED = {"__init__.py", "channels.py", "fast.py", "regenerate.py"}

# Reference values: docs/protocol.md (lcm-gen 1.5.3 on Cheetah-Software
# c71c5a1). type: (base hash, fingerprint, encoded bytes incl. the 8-byte fingerprint)
SHEET_ROBOT = {
    "leg_control_command_lcmt": (0x93BFBC95A989BB67, 0x277F792B531376CF, 488),
    "leg_control_data_lcmt": (0xA7D2775A407DECA7, 0x4FA4EEB480FBD94F, 248),
    "state_estimator_lcmt": (0xC329843A643AAE5B, 0x86530874C8755CB7, 96),
    "microstrain_lcmt": (0x710A98F509C97D55, 0xE21531EA1392FAAA, 76),
    "gamepad_lcmt": (0x37C71CC8957B05CF, 0x6F8E39912AF60B9E, 80),
    "spi_command_t": (0xECC8EAA6369BC167, 0xD991D54C6D3782CF, 264),
    "spi_data_t": (0x9D2FA835A926BF27, 0x3A5F506B524D7E4F, 124),
    "cheetah_visualization_lcmt": (0xE9E9209BB36F494F, 0xD3D2413766DE929F, 100),
}

# Every other fingerprint on the sheet: the remaining Cheetah-Software types (section 2), the
# walk-these-ways types that reuse the Cheetah names (section 3.15) and the Cheetah-Software-RL
# bridge types (section 3.16). A project type must collide with none of them either.
SHEET_OTHER_FINGERPRINTS = {
    "vectornav_lcmt": 0xEAF20DBD97EFD7B9,
    "rc_channels_t": 0xBFAE3C668B48A080,
    "spi_torque_t": 0x508E263BB0CB6A4F,
    "simulator_lcmt": 0x938B89FE2704E97C,
    "control_parameter_request_lcmt": 0xD04FD3ECA4A52D73,
    "sim_command_t": 0x65CD25A440A678BC,
    "wbc_test_data_t": 0xB46F86FCE800FEB2,
    "qp_controller_data_t": 0x510AE6E401BD809D,
    "two_contact_stand_data_t": 0x3A474A5521A1B558,
    "rpc_data_t": 0xF2679807E908640D,
    "rpc_data_clean_t": 0x8ACF34CCB64BF900,
    "rpc_inputs_t": 0x273B35AA16692262,
    "rpc_outputs_t": 0x913CCE0047AE0113,
    "ecat_command_t": 0x5A07063DD28B1E69,
    "ecat_data_t": 0x5BA6FE073AB975F8,
    "heightmap_t": 0x3B90DC59B5359DCF,
    "traversability_map_t": 0x0CB76B76A8383192,
    "rs_pointcloud_t": 0x2C177920E1C6A13D,
    "localization_lcmt": 0x786805DCF8F7AE70,
    "velocity_visual_t": 0x273EE2A800536F17,
    "obstacle_visual_t": 0xEE9E455BA06A6EFB,
    "vision_data_t": 0xCA9B3AE68DEB5DAD,
    "wtw leg_control_data_lcmt": 0x5352516A697F890F,
    "wtw state_estimator_lcmt": 0xD50F90505DFFCB6D,
    "wtw pd_tau_targets_lcmt": 0xDB10251DE2523982,
    "wtw rc_command_lcmt": 0x8EE4D605D87CFBC5,
    "rl_robot_state_lcmt": 0x0F474F6493EEBEAD,
    "rl_policy_cmd_lcmt": 0x7EB97ED9CBA22B09,
}

ALL_TYPES = {**ROBOT_TYPES, **PROJECT_TYPES}

_INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def fingerprint(cls: type) -> int:
    return struct.unpack(">Q", cls._get_packed_fingerprint())[0]


def _random_scalar(typename: str, rng: random.Random):
    if typename == "float":
        # float32-representable, so that the round trip is exact
        return float(np.float32(rng.uniform(-1e3, 1e3)))
    if typename == "double":
        return rng.uniform(-1e6, 1e6)
    if typename in _INT_RANGES:
        lo, hi = _INT_RANGES[typename]
        return rng.choice([lo, hi, 0, rng.randint(lo, hi)])
    if typename == "string":
        return "".join(
            rng.choice("abcdefghijklmnopqrstuvwxyz0123456789_-/.") for _ in range(rng.randint(0, 40))
        )
    if typename == "boolean":
        return rng.choice([True, False])
    if typename == "byte":
        return rng.randint(0, 255)
    raise AssertionError(f"no generator for LCM type {typename}")


def _random_value(typename: str, dims: list[int] | None, rng: random.Random):
    if not dims:
        return _random_scalar(typename, rng)
    return [_random_value(typename, dims[1:], rng) for _ in range(dims[0])]


def random_message(cls: type, seed: int):
    rng = random.Random(seed)
    msg = cls()
    for name, typename, dims in zip(cls.__slots__, cls.__typenames__, cls.__dimensions__, strict=True):
        setattr(msg, name, _random_value(typename, dims, rng))
    return msg


def as_lists(value):
    if isinstance(value, (list, tuple)):
        return [as_lists(v) for v in value]
    return value


# --- wire compatibility with Cheetah-Software ------------------------------------------------------


def test_sheet_fingerprints_are_rotated_base_hashes():
    # sanity check of the reference table itself (section 1: fp = rotl(base, 1) for flat types)
    for base, fp, _size in SHEET_ROBOT.values():
        assert ((base << 1) | (base >> 63)) & 0xFFFFFFFFFFFFFFFF == fp


@pytest.mark.parametrize("name", sorted(SHEET_ROBOT))
def test_robot_fingerprint_and_size_match_sheet(name):
    cls = ROBOT_TYPES[name]
    _base, fp, size = SHEET_ROBOT[name]
    assert cls.__name__ == name
    assert fingerprint(cls) == fp, f"{name}: 0x{fingerprint(cls):016x} != sheet 0x{fp:016x}"
    assert cls().get_hash() == fp
    assert len(cls().encode()) == size
    assert len(random_message(cls, 1).encode()) == size


def test_exactly_the_eight_robot_types():
    assert set(ROBOT_TYPES) == set(SHEET_ROBOT)
    assert all(name.startswith("eat_") for name in PROJECT_TYPES)
    assert set(PROJECT_TYPES) == {"eat_telemetry_t", "eat_twin_control_t", "eat_twin_status_t", "eat_run_cmd_t",
                                  "eat_guard_status_t"}


def test_lcm_sources_have_no_package_statement():
    srcs = sorted((PACKAGE_DIR / "lcm").glob("*.lcm"))
    assert {p.stem for p in srcs} == set(ALL_TYPES)
    for path in srcs:
        for line in path.read_text().splitlines():
            code = line.split("//", 1)[0].strip()
            assert not code.startswith("package"), f"{path.name} declares a package"


def test_field_layouts_match_sheet_offsets():
    # spot checks of section 3: byte offset of a field = offset of a marker value in the encoding
    def offset_of(cls, field, index=0):
        msg = cls()
        value = getattr(msg, field)
        marker = 1234.5
        if isinstance(value, list):
            value[index] = marker
        else:
            setattr(msg, field, marker)
        return msg.encode().index(struct.pack(">f", marker))

    assert offset_of(lcm_types.leg_control_command_lcmt, "q_des") == 104
    assert offset_of(lcm_types.leg_control_command_lcmt, "kd_joint") == 440
    assert offset_of(lcm_types.leg_control_data_lcmt, "tau_est") == 200
    assert offset_of(lcm_types.state_estimator_lcmt, "quat") == 80
    assert offset_of(lcm_types.microstrain_lcmt, "acc") == 48
    assert offset_of(lcm_types.gamepad_lcmt, "leftStickAnalog") == 64
    assert offset_of(lcm_types.spi_command_t, "tau_knee_ff") == 232
    assert offset_of(lcm_types.cheetah_visualization_lcmt, "rgba") == 84


# --- project types -------------------------------------------------------------------------------


def test_project_fingerprints_distinct_from_robot_types():
    robot = {fingerprint(cls) for cls in ROBOT_TYPES.values()}
    known = robot | set(SHEET_OTHER_FINGERPRINTS.values())
    project = [fingerprint(cls) for cls in PROJECT_TYPES.values()]
    assert len(set(project)) == len(project)
    for name, cls in PROJECT_TYPES.items():
        assert fingerprint(cls) not in known, f"{name} collides with a robot/known type"
    assert len(TYPES_BY_FINGERPRINT) == len(ALL_TYPES)


def test_project_type_layouts():
    tel = lcm_types.eat_telemetry_t()
    assert len(tel.action) == 12 and len(tel.q_des) == 12
    assert len(tel.observation) == 45 and len(tel.embodiment) == 3
    # 3 int64 + 2 float + 2 int32 + (12+12+45+3) float + string (4 + len + NUL) + float
    tel.policy = "eat-v1"
    assert len(tel.encode()) == 8 + 24 + 8 + 8 + 4 * 72 + 4 + 7 + 4
    assert len(lcm_types.eat_twin_control_t().encode()) == 8 + 8 + 4 + 4 + 12 + 12 + 4 + 4 + 4 + 4
    assert len(lcm_types.eat_twin_status_t().encode()) == 8 + 8 + 8 + 8 + 4 + 4 + 12 + 12 + 16 + 4
    # the guard's types: run -> guard (sequence, mode, then leg_control_command_lcmt's q_des, kp_joint, kd_joint)
    run = lcm_types.eat_run_cmd_t()
    assert len(run.q_des) == len(run.kp_joint) == len(run.kd_joint) == 12
    assert len(run.encode()) == 8 + 8 + 8 + 4 + 3 * 12 * 4
    assert len(lcm_types.eat_guard_status_t().encode()) == 8 + 8 + 4 + 4 + 8 + 8 + 8


def test_types_by_fingerprint():
    for cls in ALL_TYPES.values():
        data = random_message(cls, 7).encode()
        assert TYPES_BY_FINGERPRINT[data[:8]] is cls
        assert lcm_types.type_of(data) is cls
    assert lcm_types.type_of(b"\0" * 16) is None


# --- generated code ------------------------------------------------------------------------------


def test_regenerate_is_byte_identical(tmp_path):
    produced = generate(tmp_path / "gen")
    names = {p.name for p in produced}
    assert names == {f"{name}.py" for name in ALL_TYPES}
    for path in produced:
        assert path.parent == tmp_path / "gen", "a package statement slipped in (nested output)"
        committed = PACKAGE_DIR / path.name
        assert committed.is_file(), f"{path.name} not committed"
        assert committed.read_bytes() == path.read_bytes(), (
            f"{path.name} differs: run python -m lcm_types.regenerate"
        )
    committed_generated = {p.name for p in PACKAGE_DIR.glob("*.py")} - NON_GENERATED
    assert committed_generated == names, "stale generated module committed"


def test_package_reexports():
    from lcm_types import leg_control_command_lcmt

    assert isinstance(leg_control_command_lcmt, type)
    assert len(leg_control_command_lcmt().encode()) == 488
    for name, cls in ALL_TYPES.items():
        assert getattr(lcm_types, name) is cls
        assert cls.__name__ == name
        assert name in lcm_types.__all__


# --- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ALL_TYPES))
def test_round_trip_random(name):
    cls = ALL_TYPES[name]
    for seed in range(5):
        msg = random_message(cls, seed)
        data = msg.encode()
        back = cls.decode(data)
        for field in cls.__slots__:
            assert as_lists(getattr(back, field)) == as_lists(getattr(msg, field)), f"{name}.{field}"
        assert back.encode() == data


@pytest.mark.parametrize("name", sorted(ALL_TYPES))
def test_decode_wrong_fingerprint_raises(name):
    cls = ALL_TYPES[name]
    data = bytearray(random_message(cls, 3).encode())
    data[7] ^= 0x01
    with pytest.raises(ValueError):
        cls.decode(bytes(data))
    # a message of another type is rejected too
    other = (
        lcm_types.leg_control_data_lcmt
        if cls is not lcm_types.leg_control_data_lcmt
        else lcm_types.spi_data_t
    )
    with pytest.raises(ValueError):
        cls.decode(random_message(other, 3).encode())


def test_wtw_leg_control_data_is_rejected():
    # a walk-these-ways leg_control_data_lcmt (section 3.15): same first 240 B payload, 3 more int64
    wtw = struct.pack(">Q", SHEET_OTHER_FINGERPRINTS["wtw leg_control_data_lcmt"]) + bytes(240 + 24)
    with pytest.raises(ValueError):
        lcm_types.leg_control_data_lcmt.decode(wtw)
    with pytest.raises(ValueError):
        fast.decode_leg_control_data(wtw)


# --- fast codecs ---------------------------------------------------------------------------------


def _arrays(rng: np.random.Generator, *sizes: int) -> list[np.ndarray]:
    return [rng.standard_normal(n) * 10 for n in sizes]


def _set(msg, names, values):
    for name, value in zip(names, values, strict=True):
        setattr(msg, name, [float(x) for x in value])
    return msg


@pytest.mark.parametrize("seed", range(10))
def test_fast_leg_control_data(seed):
    rng = np.random.default_rng(seed)
    values = _arrays(rng, *(12,) * 5)
    ref = _set(lcm_types.leg_control_data_lcmt(), fast.LEG_CONTROL_DATA_FIELDS, values).encode()
    assert fast.encode_leg_control_data(*values) == ref
    assert fast.encode_leg_control_data(*[v.tolist() for v in values]) == ref
    assert fast.encode_leg_control_data(*[v.astype(np.float32) for v in values]) == ref
    assert fast.encode_leg_control_data(*[v.reshape(4, 3) for v in values]) == ref
    assert len(ref) == fast.LEG_CONTROL_DATA_SIZE
    decoded = fast.decode_leg_control_data(ref)
    gen = lcm_types.leg_control_data_lcmt.decode(ref)
    for name in fast.LEG_CONTROL_DATA_FIELDS:
        assert decoded[name].dtype == np.float32 and decoded[name].shape == (12,)
        np.testing.assert_array_equal(decoded[name], np.array(getattr(gen, name), dtype=np.float32))


@pytest.mark.parametrize("seed", range(10))
def test_fast_state_estimator(seed):
    rng = np.random.default_rng(seed)
    values = _arrays(rng, 3, 3, 3, 3, 3, 3, 4)
    ref = _set(lcm_types.state_estimator_lcmt(), fast.STATE_ESTIMATOR_FIELDS, values).encode()
    assert fast.encode_state_estimator(*values) == ref
    assert fast.encode_state_estimator(*[tuple(v.tolist()) for v in values]) == ref
    assert len(ref) == fast.STATE_ESTIMATOR_SIZE
    decoded = fast.decode_state_estimator(ref)
    gen = lcm_types.state_estimator_lcmt.decode(ref)
    for name in fast.STATE_ESTIMATOR_FIELDS:
        np.testing.assert_array_equal(decoded[name], np.array(getattr(gen, name), dtype=np.float32))


@pytest.mark.parametrize("seed", range(10))
def test_fast_microstrain(seed):
    rng = np.random.default_rng(seed)
    quat, rpy, omega, acc = _arrays(rng, 4, 3, 3, 3)
    good, bad = int(rng.integers(0, 2**62)), int(rng.integers(-(2**62), 2**62))
    msg = _set(lcm_types.microstrain_lcmt(), ("quat", "rpy", "omega", "acc"), (quat, rpy, omega, acc))
    msg.good_packets, msg.bad_packets = good, bad
    ref = msg.encode()
    assert fast.encode_microstrain(quat, rpy, omega, acc, good, bad) == ref
    assert fast.encode_microstrain(quat.tolist(), rpy, omega, acc, np.int64(good), np.int64(bad)) == ref
    assert fast.encode_microstrain_sample(np.concatenate([quat, rpy, omega, acc]), good, bad) == ref
    assert len(ref) == fast.MICROSTRAIN_SIZE


@pytest.mark.parametrize("seed", range(10))
def test_fast_leg_control_command(seed):
    rng = np.random.default_rng(seed)
    values = _arrays(rng, *(12,) * 10)
    gen_msg = _set(lcm_types.leg_control_command_lcmt(), fast.LEG_CONTROL_COMMAND_FIELDS, values)
    ref = gen_msg.encode()
    assert fast.encode_leg_control_command(*values) == ref
    assert fast.encode_leg_control_command(*[v.tolist() for v in values]) == ref
    assert len(ref) == fast.LEG_CONTROL_COMMAND_SIZE

    decoded = fast.decode_leg_control_command(ref)
    gen = lcm_types.leg_control_command_lcmt.decode(ref)
    assert list(decoded) == list(fast.LEG_CONTROL_COMMAND_FIELDS)
    for name in fast.LEG_CONTROL_COMMAND_FIELDS:
        assert decoded[name].dtype == np.float32 and decoded[name].shape == (12,)
        np.testing.assert_array_equal(decoded[name], np.array(getattr(gen, name), dtype=np.float32))
    # also from bytearray / memoryview (lcm handlers get bytes, log readers may not)
    np.testing.assert_array_equal(fast.decode_leg_control_command(bytearray(ref))["q_des"], decoded["q_des"])
    np.testing.assert_array_equal(
        fast.decode_leg_control_command(memoryview(ref))["kd_joint"], decoded["kd_joint"]
    )


def test_fast_special_values_match_generated():
    values = [np.zeros(12) for _ in range(5)]
    values[0][:4] = [np.inf, -np.inf, -0.0, 1e-45]
    values[1][:3] = [np.finfo(np.float32).max, np.finfo(np.float32).tiny, 3.141592653589793]
    ref = _set(lcm_types.leg_control_data_lcmt(), fast.LEG_CONTROL_DATA_FIELDS, values).encode()
    assert fast.encode_leg_control_data(*values) == ref
    nan = fast.encode_leg_control_data(np.full(12, np.nan), *values[1:])
    assert np.isnan(fast.decode_leg_control_data(nan)["q"]).all()


def test_fast_wrong_lengths_raise():
    z12 = np.zeros(12)
    with pytest.raises(ValueError, match="qd"):
        fast.encode_leg_control_data(z12, np.zeros(11), z12, z12, z12)
    with pytest.raises(ValueError, match="kd_joint"):
        fast.encode_leg_control_command(*[z12] * 9, np.zeros(13))
    with pytest.raises(ValueError):
        fast.encode_leg_control_data(z12, np.zeros((4, 4)), z12, z12, z12)
    with pytest.raises(ValueError, match="quat"):
        fast.encode_state_estimator(*[np.zeros(3)] * 6, np.zeros(3))
    with pytest.raises(ValueError, match="acc"):
        fast.encode_microstrain(np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(2), 0, 0)


def test_fast_decode_rejects_bad_input():
    data = fast.encode_leg_control_command(*[np.ones(12)] * 10)
    with pytest.raises(ValueError, match="fingerprint"):
        fast.decode_leg_control_command(b"\0" * 8 + data[8:])
    with pytest.raises(ValueError, match="488"):
        fast.decode_leg_control_command(data[:-4])
    with pytest.raises(ValueError, match="488"):
        fast.decode_leg_control_command(data + b"\0")
    with pytest.raises(ValueError):
        fast.decode_leg_control_command(b"")
    # a leg_control_data message is not a command
    with pytest.raises(ValueError):
        fast.decode_leg_control_command(fast.encode_leg_control_data(*[np.ones(12)] * 5))
    with pytest.raises(ValueError):
        fast.decode_state_estimator(data)


# --- transport -----------------------------------------------------------------------------------


def test_memq_round_trip():
    lc = lcm.LCM("memq://")
    received = []

    def handler(channel, data):
        received.append((channel, lcm_types.leg_control_data_lcmt.decode(data), data))

    sub = lc.subscribe(LEG_DATA, handler)
    try:
        rng = np.random.default_rng(42)
        values = _arrays(rng, *(12,) * 5)
        data = fast.encode_leg_control_data(*values)
        lc.publish(LEG_DATA, data)
        lc.publish("other_channel", lcm_types.state_estimator_lcmt().encode())
        for _ in range(10):
            if received:
                break
            lc.handle_timeout(200)
        assert len(received) == 1
        channel, msg, raw = received[0]
        assert channel == LEG_DATA
        assert raw == data
        np.testing.assert_array_equal(np.array(msg.q, dtype=np.float32), values[0].astype(np.float32))
        np.testing.assert_array_equal(np.array(msg.tau_est, dtype=np.float32), values[4].astype(np.float32))
    finally:
        lc.unsubscribe(sub)
