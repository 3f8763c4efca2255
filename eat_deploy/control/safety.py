"""THE safety limits and checks of the onboard controller (``eat-deploy run`` and ``demo``).

Every number the controller uses to decide "this is not safe" lives here, with its reason.
The robot side (stock ``MiniCheetahSpi_Controller`` on ``spi_debug_cmd``) checks nothing
but the spine torque clamp and **holds the last command forever**, so these checks are the
only ones between a bad policy output and the motors.

Limits
------

=====================  ==============  =====================================================
limit                  value           reason
=====================  ==============  =====================================================
state staleness        50 ms           25 state periods at 500 Hz, 2.5 policy periods; a
                                       sender that stops is caught after 50 ms and the
                                       damping command goes out at once (not at the next
                                       policy tick)
lock-step turn signal  1.0 s wall      ``--lockstep``: no ``eat_twin_status`` turn for 1 s
                                       -> stale (the twin is gone); state age itself is
                                       then counted in steps (50 ms = 3 turns without state)
tilt                   0.5 rad         \\|roll\\| or \\|pitch\\| >= 0.5 rad, the MIT
                                       ``SafetyChecker`` value (Cheetah-Software's SafetyChecker); gates
                                       the start (refuse) and trips the run (damping)
action range           \\|a\\| <= 25     raw network output; 25 x 0.25 rad = 6.25 rad, beyond
                                       every joint's range: such an output is a broken
                                       policy, not a gait.  NaN/Inf are always rejected
q_des joint limits     see below       targets are clamped (not rejected) into the range
                                       the legs reach without self-collision
q_des step             0.4 rad/step    per 20 ms policy step (20 rad/s, half the 40 rad/s
                                       no-load joint speed); targets are rate-limited, not
                                       rejected
inference time         50 ms           one policy call longer than the staleness limit
                                       means the command is built from state the robot
                                       has already left (wall-clock runs only)
damping                kp 0, kd 1.0    damping-only stop (``edampCommand``-like): the
                                       robot sinks slowly; 1.0 N m s/rad is twice the policy
                                       kd, 10 N m at 10 rad/s, under the spine clamp
=====================  ==============  =====================================================

Joint limits for targets: the ``target`` columns of the robot's one joint-limit table
(``sim_twin.robot.JOINT_LIMITS``, with its sources), inside the mechanical range the twin's
joints have: abad +-1.0 rad (spine soft stop is 1.5), hip +-2.6 rad (URDF thigh range), knee
[0.2, 2.7] rad (2.7 = the fold pose; the knee has no spine soft stop at all, so a negative,
hyper-extended target is clamped here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lcm_types.channels import SafetyEvent
from sim_twin import robot
from sim_twin.embodiment import RANGE_TOL, Embodiment, EmbodimentBox

# --- limits ----------------------------------------------------------------------------------------
STALE_TIMEOUT_S = 0.050
LOCKSTEP_STALE_TIMEOUT_S = 1.0
TILT_LIMIT_RAD = 0.5
ACTION_LIMIT = 25.0
#: the target clamp, per joint (robot order) [rad]: the robot's joint-limit table
JOINT_LOWER = robot.TARGET_LOWER
JOINT_UPPER = robot.TARGET_UPPER
MAX_TARGET_STEP_RAD = 0.4
DAMPING_KD = 1.0
INFERENCE_LIMIT_S = 0.050
#: gains while standing up, holding the stand and running the policy (Cheetah-Software's stand-up)
POLICY_KP = robot.POLICY_KP
POLICY_KD = robot.POLICY_KD


@dataclass(frozen=True)
class Check:
    """The outcome of one check: ``event`` NONE means OK; ``detail`` says why otherwise."""

    event: SafetyEvent = SafetyEvent.NONE
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.event == SafetyEvent.NONE


OK = Check()


# --- checks ----------------------------------------------------------------------------------------
def check_staleness(
    now: float, received_at: float | None, timeout: float = STALE_TIMEOUT_S, what: str = "state"
) -> Check:
    """Stale if nothing was ever received, or the last message is older than ``timeout`` [s]."""
    if received_at is None:
        return Check(SafetyEvent.STALE_STATE, f"no {what} received")
    age = now - received_at
    if age > timeout:
        return Check(SafetyEvent.STALE_STATE, f"{what} is {age * 1e3:.0f} ms old (limit {timeout * 1e3:.0f} ms)")
    return OK


def check_tilt(rpy: np.ndarray, limit: float = TILT_LIMIT_RAD) -> Check:
    """Tilt trip: |roll| or |pitch| >= limit (MIT SafetyChecker); non-finite angles trip too."""
    roll, pitch = float(rpy[0]), float(rpy[1])
    if not (np.isfinite(roll) and np.isfinite(pitch)):
        return Check(SafetyEvent.NON_FINITE, f"orientation is not finite (roll {roll}, pitch {pitch})")
    if abs(roll) >= limit or abs(pitch) >= limit:
        return Check(SafetyEvent.TILT, f"tilted: roll {roll:+.2f} rad, pitch {pitch:+.2f} rad (limit {limit} rad)")
    return OK


def check_inference_time(seconds: float, limit: float | None = INFERENCE_LIMIT_S) -> Check:
    """One policy call must finish within ``limit`` (None: not checked, e.g. lock-step runs)."""
    if limit is not None and seconds > limit:
        return Check(
            SafetyEvent.INFERENCE_OVERRUN, f"policy inference took {seconds * 1e3:.1f} ms (limit {limit * 1e3:.0f} ms)"
        )
    return OK


def check_finite(name: str, values: np.ndarray) -> Check:
    values = np.asarray(values)
    if not np.all(np.isfinite(values)):
        bad = np.flatnonzero(~np.isfinite(values)).tolist()
        return Check(SafetyEvent.NON_FINITE, f"{name} has non-finite values at indices {bad}")
    return OK


def check_action(action: np.ndarray, limit: float = ACTION_LIMIT) -> Check:
    """A policy action (12,) must be finite and within +-limit."""
    action = np.asarray(action, dtype=np.float64).reshape(-1)
    if action.shape != (robot.NUM_JOINTS,):
        return Check(SafetyEvent.NON_FINITE, f"action has shape {action.shape}, expected (12,)")
    c = check_finite("action", action)
    if not c.ok:
        return c
    worst = int(np.argmax(np.abs(action)))
    if abs(action[worst]) > limit:
        return Check(
            SafetyEvent.JOINT_POSITION_LIMIT,
            f"action out of range: a[{worst}] ({robot.JOINT_NAMES[worst]}) = {action[worst]:.3g}, limit +-{limit:g}",
        )
    return OK


def clamp_q_des(
    q_des: np.ndarray, previous: np.ndarray | None, max_step: float = MAX_TARGET_STEP_RAD
) -> tuple[np.ndarray, bool]:
    """Clamp targets into the joint limits and to +-max_step from ``previous``.

    Returns (clamped q_des, whether anything was changed).  ``q_des`` must be finite
    (checked before).
    """
    q = np.asarray(q_des, dtype=np.float64)
    out = np.clip(q, JOINT_LOWER, JOINT_UPPER)
    if previous is not None:
        prev = np.asarray(previous, dtype=np.float64)
        out = np.clip(out, prev - max_step, prev + max_step)
    return out, bool(np.any(out != q))


def check_embodiment(
    e: Embodiment,
    policy_range: tuple[np.ndarray, np.ndarray] | None,
    allow_extrapolation: bool = False,
    tol: float = RANGE_TOL,
    envelope: EmbodimentBox | None = None,
) -> str | None:
    """None when ``e`` may run, else the reason (refuse to start): :func:`judge_embodiment`'s refusal."""
    training = None if policy_range is None else EmbodimentBox.of(*policy_range)
    return judge_embodiment(e, training, envelope, allow_extrapolation, tol).refusal


@dataclass(frozen=True)
class EmbodimentVerdict:
    """May ``e`` run: ``refusal`` (None: yes), the one ``note`` to say, whether it runs past its limit."""

    refusal: str | None = None
    note: str | None = None
    extrapolating: bool = False


def embodiment_limits(policy) -> tuple[EmbodimentBox | None, EmbodimentBox | None, EmbodimentBox | None]:
    """(training range, trained shapes, measured envelope) of a policy; each None where it has none.

    The training range is ``embodiment_range()`` (None: the policy ignores e or has one shape); the trained
    shapes are that range, or the one shape of a single-shape policy (``config["embodiment"]``); the envelope is
    ``config["envelope"]["box"]`` (``eat-deploy policy envelope --write``).
    """
    rng = policy.embodiment_range() if hasattr(policy, "embodiment_range") else None
    training = None if rng is None else EmbodimentBox.of(*rng)
    config = getattr(policy, "config", None) or {}
    single = config.get("embodiment")
    trained = training or (None if single is None else EmbodimentBox.of(single, single))
    box = (config.get("envelope") or {}).get("box")
    envelope = None if box is None else EmbodimentBox.of(*box)
    return training, trained, envelope


def embodiment_limit(policy) -> EmbodimentBox | None:
    """The box a run is held to: the measured envelope, else the training range (None: no limit)."""
    training, _, envelope = embodiment_limits(policy)
    return envelope or training


def _describe(box: EmbodimentBox) -> str:
    """``torso 0.25-0.4, front 0.175-0.3, hind 0.15-0.25`` (one value where the box is one value thick)."""
    return ", ".join(f"{name} " + (f"{lo:.3g}-{hi:.3g}" if hi > lo else f"{lo:.3g}") for name, lo, hi in
                     zip(("torso", "front", "hind"), box.low, box.high, strict=True))


def judge_embodiment(
    e: Embodiment,
    training: EmbodimentBox | None,
    envelope: EmbodimentBox | None = None,
    allow_extrapolation: bool = False,
    tol: float = RANGE_TOL,
    trained: EmbodimentBox | None = None,
) -> EmbodimentVerdict:
    """THE embodiment rule of run and demo: inside the envelope (else the training range) runs, outside refuses.

    ``envelope``: where the policy was measured to walk; without one the training range is the limit, and
    with neither (a policy that ignores e) every shape runs.  Inside the limit but outside the ``trained``
    shapes (default: the training range), the note says so; ``allow_extrapolation`` turns a refusal into a
    warning note.
    """
    limit = envelope or training
    trained = trained or training
    if limit is None:
        return EmbodimentVerdict()
    what = "measured envelope" if envelope is not None else "training range"
    bad = [f"{n} {v:.3f} not in [{a:.3f}, {b:.3f}]" for n, v, a, b in limit.outside(e, tol)]
    if bad:
        reason = f"embodiment outside the policy's {what}: " + "; ".join(bad)
        if allow_extrapolation:
            return EmbodimentVerdict(note=f"warning: {reason}; running anyway (--allow-extrapolation)",
                                     extrapolating=True)
        return EmbodimentVerdict(refusal=reason + " (pass --allow-extrapolation to run anyway)")
    if trained is not None and not trained.contains(e, tol):
        shapes = "shape" if trained.low == trained.high else "range"
        return EmbodimentVerdict(note=f"note: {e} is outside the policy's training {shapes} ({_describe(trained)}), "
                                      f"inside its measured envelope ({_describe(limit)})")
    return EmbodimentVerdict()


# --- commands --------------------------------------------------------------------------------------
def damping_gains() -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd) of the damping command: kp = 0, kd = DAMPING_KD on every joint."""
    return np.zeros(robot.NUM_JOINTS), np.full(robot.NUM_JOINTS, DAMPING_KD)


def policy_gains() -> tuple[np.ndarray, np.ndarray]:
    return np.full(robot.NUM_JOINTS, POLICY_KP), np.full(robot.NUM_JOINTS, POLICY_KD)


#: stand-up and hold gains, stiffer than the policy's: a kp-20 stand sags 0.1-0.3 rad at the knees
#: and pitches, a posture the experts never met at the start of a training episode (measured: the
#: forward-CoM shape 0.3,0.2,0.25 fell within 1.3 s of a kp-20 stand for every learned policy, and
#: walked 2 m in 5 s after a kp-40 stand); like Cheetah-Software's stand controllers
STAND_KP = 40.0
STAND_KD = 1.0


def stand_gains() -> tuple[np.ndarray, np.ndarray]:
    return np.full(robot.NUM_JOINTS, STAND_KP), np.full(robot.NUM_JOINTS, STAND_KD)


# --- the guard's checks (eat-deploy guard; also for run) -------------------------------------------
#: the joint-velocity limit: the no-load speed at the 24 V battery (``robot.NO_LOAD_SPEED``, 40 rad/s
#: abad and hip, 25.7 knee).  The motors cannot drive a joint faster; a measured speed beyond it is an
#: impact, a fall or an encoder fault, and the motor is then generating (measured in the twin: walking
#: peaks at 16 rad/s hip, 19 rad/s knee)
JOINT_VELOCITY_LIMIT = robot.NO_LOAD_SPEED
#: the guard's gain limits: KP_MAX = the smallest spine torque clamp (17 N m) / MAX_TARGET_STEP_RAD,
#: so one rate-limited target step never asks for more torque than the spine delivers (the stand's
#: kp 40 passes); KD_MAX = twice the damping kd, the largest kd eat-deploy sends
KP_MAX = float(robot.SPINE_TORQUE_LIMIT.min()) / MAX_TARGET_STEP_RAD
KD_MAX = 2.0 * DAMPING_KD
#: the gamepad stream (``interface``, ~60 Hz from Cheetah's GUI) is stale after this [s]: the
#: operator's B/Back stop is then gone, so the guard takes over (same 50 ms as the state)
GAMEPAD_STALE_TIMEOUT_S = STALE_TIMEOUT_S
#: float32 rounding of targets on the wire (2.7 is 2.70000005 as a float32) [rad]
TARGET_TOLERANCE_RAD = 1e-5


def check_joint_velocity(qd: np.ndarray, limit: np.ndarray = JOINT_VELOCITY_LIMIT) -> Check:
    """Joint-velocity trip (code 4): a measured |qd| beyond the no-load speed; non-finite trips too."""
    qd = np.asarray(qd, dtype=np.float64)
    finite = check_finite("qd", qd)
    if not finite.ok:
        return finite
    over = np.abs(qd) - np.asarray(limit)
    worst = int(np.argmax(over))
    if over[worst] > 0:
        lim = float(np.broadcast_to(limit, qd.shape)[worst])
        return Check(
            SafetyEvent.JOINT_VELOCITY_LIMIT,
            f"{robot.JOINT_NAMES[worst]} at {qd[worst]:+.1f} rad/s (limit {lim:.1f} rad/s, the no-load speed)",
        )
    return OK


def check_sequence(previous: int | None, current: int) -> Check:
    """Sequence check (code 9): each number is the previous + 1; the first one (previous None) is free."""
    if previous is None or current == previous + 1:
        return OK
    what = "repeated" if current == previous else "went back" if current < previous else "skipped"
    return Check(SafetyEvent.SEQUENCE_ERROR, f"sequence {what}: {current} after {previous} (expected {previous + 1})")


def check_distance(p: np.ndarray, origin: np.ndarray | None, radius: float | None) -> Check:
    """Geofence (code 10): horizontal distance of ``p`` from ``origin`` beyond ``radius`` [m] (None: off)."""
    if radius is None or origin is None:
        return OK
    d = float(np.hypot(p[0] - origin[0], p[1] - origin[1]))
    if not np.isfinite(d):
        return Check(SafetyEvent.NON_FINITE, "position is not finite")
    if d > radius:
        return Check(SafetyEvent.DISTANCE_LIMIT, f"{d:.2f} m from the start (radius {radius:g} m)")
    return OK


def check_joint_targets(q_des: np.ndarray, active: np.ndarray | None = None) -> Check:
    """Targets inside the target limits (code 3), within float32 rounding; ``active``: joints with kp > 0
    (a target under kp 0 acts on nothing).  ``q_des`` must be finite (checked before)."""
    q = np.asarray(q_des, dtype=np.float64)
    out = (q < JOINT_LOWER - TARGET_TOLERANCE_RAD) | (q > JOINT_UPPER + TARGET_TOLERANCE_RAD)
    if active is not None:
        out &= np.asarray(active, dtype=bool)
    if np.any(out):
        j = int(np.flatnonzero(out)[0])
        return Check(
            SafetyEvent.JOINT_POSITION_LIMIT,
            f"target {robot.JOINT_NAMES[j]} = {q[j]:+.3f} rad outside [{JOINT_LOWER[j]:+.2f}, {JOINT_UPPER[j]:+.2f}]",
        )
    return OK


def check_gains(kp: np.ndarray, kd: np.ndarray) -> str | None:
    """None when 0 <= kp <= KP_MAX and 0 <= kd <= KD_MAX on every joint (finite, checked before), else why."""
    for name, gains, top in (("kp", np.asarray(kp), KP_MAX), ("kd", np.asarray(kd), KD_MAX)):
        bad = np.flatnonzero((gains < 0) | (gains > top))
        if bad.size:
            j = int(bad[0])
            return f"{name} {robot.JOINT_NAMES[j]} = {gains[j]:.3g} outside [0, {top:.3g}]"
    return None
