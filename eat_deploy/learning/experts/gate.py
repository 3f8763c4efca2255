"""The gait gate: deterministic episodes that decide when an expert is good enough.

The stopping rule of training, the parent choice and ``experts check`` all use this gate (distance,
falls, per-foot duty, heading drift on deterministic 20 s episodes), never training statistics,
because three-legged and drifting gaits look like walking in the training returns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eat_deploy.errors import UserError
from eat_deploy.learning.experts.envs import clean_env, v2_clean_randomization, v2_env  # noqa: F401 (re-exported)
from eat_deploy.learning.experts.registry import EXPERTS_DIR, load_manifest

#: pass: mean distance >= this fraction of the commanded 0.5 m/s x 20 s, etc.
GATE_DISTANCE_FRACTION = 0.8
GATE_MAX_FALL_RATE = 0.05
GATE_MIN_DUTY = 0.25
GATE_MAX_DRIFT_DEG = 15.0
GATE_EPISODES = 20
GATE_SECONDS = 20.0
#: seed of the training gate's episodes (the stopping rule)
GATE_SEED = 4321
#: seed of the check's episodes: not the training gate's, so the check is an independent test
CHECK_SEED = 2027
#: the cheap screen that decides whether the full gate is worth running
SCREEN_EPISODES = 8
SCREEN_SECONDS = 6.0


def forward_speed() -> float:
    """The commanded forward speed (m/s) every expert is trained and gated on."""
    from sim_twin.policy_io import FORWARD_COMMAND

    return float(FORWARD_COMMAND[0])


def evaluate(act_fns, shapes, episodes: int = GATE_EPISODES, seconds: float = GATE_SECONDS, seed: int = 1234,
             dt: float = 0.005, decimation: int = 4, nthread: int = 1, obs_spec=None) -> list[dict]:
    """Deterministic episodes of each (act_fn, shape) pair in ONE mixed-shape batch.

    ``act_fns[i]`` maps (B, obs_dim) observations to (B, 12) actions (``obs_spec``: the layout they
    take, default the experts' 45-D one).  Each step is the controller's, batched: action check (a
    robot with a bad action is stopped: a fall), PD targets clamped (``control.batched_step``).
    No observation noise, no domain randomisation; the seeded legged_gym reset distribution.
    Returns per-pair metrics.
    """
    from eat_deploy.control.batched_step import ClampedEnv
    from eat_deploy.control.policy_step import ObsSpec, act_batch
    from sim_twin.embodiment import Embodiment
    from sim_twin.env import EnvConfig, Randomization, yaw_of

    shapes = [s if isinstance(s, Embodiment) else Embodiment.from_sequence(s) for s in shapes]
    k = len(shapes)
    emb = [shapes[i] for i in range(k) for _ in range(episodes)]
    # standing start: joints randomised as in training, base at rest (a random yaw-rate kick at
    # reset would add heading change the policy cannot see or undo)
    cfg = EnvConfig(dt=dt, decimation=decimation, episode_s=seconds, obs_noise=0.0, nthread=nthread,
                    reset_base_vel=0.0)
    env = ClampedEnv(emb, obs_spec or ObsSpec(), cfg=cfg, rand=Randomization.off(), seed=seed)
    n, steps = env.num_envs, env.max_episode_length
    obs = env.reset()
    alive = np.ones(n, dtype=bool)
    fell = np.zeros(n, dtype=bool)
    dist = np.zeros(n)
    yaw = np.zeros(n)
    ret = np.zeros(n)
    stance = np.zeros((n, 4))
    alive_steps = np.zeros(n)
    yaw0 = yaw_of(env.qpos[:, 3:7])
    groups = [slice(i * episodes, (i + 1) * episodes) for i in range(k)]
    actions = np.zeros((n, 12), dtype=np.float32)
    bad = np.zeros(n, dtype=bool)
    for _ in range(steps):
        for g, fn in zip(groups, act_fns, strict=True):
            actions[g], bad[g] = act_batch(fn, obs[g])
        pos, quat = env.qpos[:, :3].copy(), env.qpos[:, 3:7].copy()
        obs, rew, term, to, info = env.step(actions)
        term = term | bad
        ret += rew * alive
        stance += env.contacts * alive[:, None]
        alive_steps += alive
        now_pos = info.get("pos", pos)
        now_quat = info.get("quat", quat)
        ended = alive & (term | to)
        dist = np.where(alive, now_pos[:, 0], dist)
        yaw = np.where(alive, yaw_of(now_quat), yaw)
        fell |= alive & term
        alive &= ~ended
        if not alive.any():
            break
    drift = np.degrees(np.abs((yaw - yaw0 + np.pi) % (2 * np.pi) - np.pi))
    duty = stance / np.maximum(alive_steps, 1)[:, None]
    return [_metrics(shapes[i], dist[g], fell[g], ret[g], duty[g], drift[g], episodes, seconds)
            for i, g in enumerate(groups)]


def _metrics(shape, dist, fell, ret, duty, drift, episodes: int, seconds: float) -> dict:
    """One pair's gate record: the episode means, pass/fail and the quality score."""
    target = forward_speed() * seconds
    m = {
        "shape": shape.to_list(),
        "distance_m": round(float(dist.mean()), 3),
        "fall_rate": round(float(fell.mean()), 3),
        "return": round(float(ret.mean()), 3),
        "duty": [round(float(v), 3) for v in duty.mean(axis=0)],
        "heading_drift_deg": round(float(drift.mean()), 2),
        "episodes": episodes,
        "seconds": seconds,
    }
    m["pass"] = bool(m["distance_m"] >= GATE_DISTANCE_FRACTION * target
                     and m["fall_rate"] <= GATE_MAX_FALL_RATE
                     and min(m["duty"]) >= GATE_MIN_DUTY
                     and m["heading_drift_deg"] <= GATE_MAX_DRIFT_DEG * seconds / 20.0)
    m["score"] = quality_score(m, target)
    return m


def quality_score(m: dict, target: float) -> float:
    """Gait quality for choosing parents: distance share, minus falls, drift and foot imbalance."""
    return round(min(m["distance_m"] / target, 1.2) - 2 * m["fall_rate"] - m["heading_drift_deg"] / 60
                 - 2 * max(0.0, GATE_MIN_DUTY + 0.1 - min(m["duty"])), 4)


def screen_ok(m: dict) -> bool:
    """Relaxed gate for the short screen: only decides whether the full gate is worth running."""
    target = forward_speed() * m["seconds"]
    return bool(m["distance_m"] >= 0.6 * target and m["fall_rate"] <= 0.125 and min(m["duty"]) >= GATE_MIN_DUTY
                and m["heading_drift_deg"] <= 2 * GATE_MAX_DRIFT_DEG * m["seconds"] / 20.0)


def passes_with_margin(gate: dict, margin: float = 1.0) -> bool:
    """The gate passed with ``margin`` times the required distance (``--refine`` asks for 1.05)."""
    return bool(gate["pass"] and gate["distance_m"]
                >= margin * GATE_DISTANCE_FRACTION * forward_speed() * gate["seconds"])


def check_experts(experts_dir: Path = EXPERTS_DIR, episodes: int = GATE_EPISODES, nthread: int = 2,
                  seed: int = CHECK_SEED) -> dict:
    """Every expert of a registry on its own shape, in one batch: per-expert gate records and the pass count.

    The gate is the registry's task's (``manifest["task"]``): v1's for the bundled experts, :func:`evaluate_v2`
    for task v2 experts.
    """
    from eat_deploy.control.policy_step import ObsSpec
    from eat_deploy.policy.base import load_policy

    manifest = load_manifest(Path(experts_dir))
    if not manifest["experts"]:
        raise UserError(f"no experts in {experts_dir} (run `eat-deploy experts train` first)")
    pols, shapes = [], []
    for r in manifest["experts"]:
        pols.append(load_policy(Path(experts_dir) / r["checkpoint"]))
        shapes.append(r["shape"])
    task = manifest.get("task", "v1")
    if task in COMMAND_TASKS:
        res = evaluate_v2([p.act for p in pols], shapes, episodes=episodes, nthread=nthread, seed=seed,
                          obs_spec=ObsSpec.of(pols[0]), task=task)
    else:
        res = evaluate([p.act for p in pols], shapes, episodes=episodes, nthread=nthread, seed=seed)
    for m in res:
        m.pop("score", None)
    return {"experts": res, "passed": sum(m["pass"] for m in res), "total": 27 if manifest.get("grid") ==
            "paper27" else len(res)}


def markdown_table(res: dict, manifest: dict) -> str:
    """The per-expert table of docs/experts.md: gate metrics plus training cost."""
    by_shape = {tuple(r["shape"]): r for r in manifest["experts"]}
    if manifest.get("task") in COMMAND_TASKS:
        return _markdown_table_v2(res, manifest, by_shape)
    rows = ["| shape (T, F, H) | distance m | fall rate | duty FR FL HR HL | heading drift deg | pass | steps | "
            "wall-clock s | parent |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in res["experts"]:
        r = by_shape.get(tuple(m["shape"]), {})
        parent = Path(r["parent"]).name if r.get("parent") else "scratch"
        rows.append(f"| {tuple(m['shape'])} | {m['distance_m']:.2f} | {m['fall_rate']:.2f} | "
                    f"{' '.join(f'{d:.2f}' for d in m['duty'])} | {m['heading_drift_deg']:.1f} | "
                    f"{'yes' if m['pass'] else 'no'} | {r.get('steps', 0):,} | {r.get('wall_s', 0):.0f} | {parent} |")
    rows.append("")
    rows.append(f"{res['passed']}/{res['total']} pass; total {manifest.get('total_steps', 0):,} steps, "
                f"{manifest.get('total_wall_s', 0) / 60:.1f} min wall-clock for the registry.")
    return "\n".join(rows)


def _markdown_table_v2(res: dict, manifest: dict, by_shape: dict) -> str:
    """The v2 gate's per-expert table, with the training cost."""
    rows = ["| shape (T, F, H) | distance m | falls clean / noisy | swing apex cm | stance FR FL HR HL | vx err m/s | "
            "yaw err rad/s | stand drift m/s | pass | steps | wall-clock s |", "| --- " * 11 + "|"]
    for m in res["experts"]:
        r = by_shape.get(tuple(m["shape"]), {})
        rows.append(f"| {tuple(m['shape'])} | {m['distance_m']:.2f} | {m['fall_rate_clean']:.2f} / "
                    f"{m['fall_rate_noisy']:.2f} | {m['swing_apex_median_m'] * 100:.1f} | "
                    f"{' '.join(f'{d:.2f}' for d in m['stance_fraction'])} | {m['vx_tracking_error_mps']:.3f} | "
                    f"{m['yaw_tracking_error_radps']:.3f} | {m['stand_drift_mps']:.3f} | "
                    f"{'yes' if m['pass'] else 'no'} | {r.get('steps', 0):,} | {r.get('wall_s', 0):.0f} |")
    rows.append("")
    rows.append(f"{res['passed']}/{res['total']} pass; total {manifest.get('total_steps', 0):,} steps, "
                f"{manifest.get('total_wall_s', 0) / 60:.1f} min wall-clock for the registry.")
    return "\n".join(rows)


# --- the v2 gate (task v2 experts: velocity commands, lifted feet, transfer randomisation) ---------------
#: every threshold of the v2 gate, in one table (docs/experts.md, "The v2 gate")
GATE_V2 = {
    "max_fall_rate_clean": 0.02,
    "max_fall_rate_noisy": 0.10,
    "min_swing_apex_median_m": 0.04,
    "stance_fraction_range": (0.35, 0.75),
    "max_vx_tracking_error_mps": 0.10,
    "max_yaw_tracking_error_radps": 0.20,
    "max_stand_drift_mps": 0.05,
}
#: task v3's gate: v2's with a 5 cm swing apex, measured with the own velocity estimate in the loop (the task's env)
GATE_V3 = {**GATE_V2, "min_swing_apex_median_m": 0.05}
#: the tasks with velocity commands and their gates (evaluate_v2 serves both)
GATES = {"v2": GATE_V2, "v3": GATE_V3}
COMMAND_TASKS = tuple(GATES)
#: the commanded (vx [m/s], yaw rate [rad/s]) pairs of the tracking test, vy 0, inside the training ranges
V2_TRACKING_COMMANDS = ((-0.3, 0.0), (0.25, 0.0), (0.5, 0.0), (1.0, 0.0), (0.5, -1.0), (0.5, 1.0),
                        (0.0, -0.5), (0.0, 0.5))
#: tracking and stand episodes: settle this long, then average over the window [s]
V2_SETTLE_S = 2.0
V2_WINDOW_S = 6.0
#: episodes per tracking pair, and of the zero command
V2_TRACKING_EPISODES = 2
V2_STAND_EPISODES = 4
#: observation noise (legged_gym noise level) of the noisy condition: the training level
V2_NOISY_OBS_NOISE = 1.0
#: the screen's bounds: one fall in its 8 clean episodes, two in its 8 noisy ones; every other bound relaxed by
#: 10 % (errors and drift times it, the apex divided by it).  Looser bounds ran the full gate (as long as 10 PPO
#: iterations) at 63 of the 89 screens of a 31-minute stock-shape trial, none of which could pass
V2_SCREEN_FALLS = (0.125, 0.25)
V2_SCREEN_RELAX = 1.1


def _rollout(env, act_fns, groups, settle_s: float = 0.0) -> dict:
    """Each robot's first episode: falls, last position, gait, and window means after ``settle_s``."""
    from eat_deploy.control.policy_step import act_batch
    from eat_deploy.learning.experts.gait import GaitRecorder, foot_heights

    n = env.num_envs
    obs = env.reset()
    alive, fell = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
    last_xy = env.qpos[:, :2].copy()
    gait = GaitRecorder(n)
    vx, wz, vxy, count = np.zeros(n), np.zeros(n), np.zeros((n, 2)), np.zeros(n)
    actions, bad = np.zeros((n, 12), dtype=np.float32), np.zeros(n, dtype=bool)
    settle = int(round(settle_s / env.cfg.policy_dt))
    for k in range(env.max_episode_length):
        for g, fn in zip(groups, act_fns, strict=True):
            actions[g], bad[g] = act_batch(fn, obs[g])
        obs, _, term, to, info = env.step(actions)
        term = term | bad
        ended = alive & (term | to)
        last_xy = np.where(alive[:, None], info["pos"][:, :2], last_xy)
        fell |= alive & term
        alive &= ~ended
        counted = alive.copy()  # rows that ended this step were reset: their state is the next episode's
        contact, height = foot_heights(env)
        gait.add(contact, height, counted)
        if k >= settle:
            s = env.base_state()
            vx += s["v_body"][:, 0] * counted
            wz += s["omega_body"][:, 2] * counted
            vxy += (s["rot"][:, :2, :] @ s["v_body"][:, :, None])[:, :, 0] * counted[:, None]
            count += counted
        if not alive.any():
            break
    c = np.maximum(count, 1)
    return {"fell": fell, "xy": last_xy, "gait": gait, "vx": vx / c, "wz": wz / c, "vxy": vxy / c[:, None]}


def evaluate_v2(act_fns, shapes, episodes: int = GATE_EPISODES, seconds: float = GATE_SECONDS, seed: int = 1234,
                nthread: int = 1, obs_spec=None, tracking_episodes: int = V2_TRACKING_EPISODES,
                stand_episodes: int = V2_STAND_EPISODES, settle_s: float = V2_SETTLE_S,
                window_s: float = V2_WINDOW_S, task: str = "v2") -> list[dict]:
    """The v2 gate of each (act_fn, shape) pair, all pairs in one batch per condition.

    Conditions, every step through the deployed clamp at a fixed command: *clean* (``episodes`` x ``seconds``
    at vx 0.5, task v2's pushes, no other randomisation): distance, clean falls, swing apex, stance;
    *noisy* (the same under ``Randomization.v2().noisy()`` and observation noise): noisy falls; *commands*
    (no pushes, no randomisation): ``tracking_episodes`` per pair of :data:`V2_TRACKING_COMMANDS` and
    ``stand_episodes`` at zero, averaged over ``window_s`` after ``settle_s``: tracking errors, stand drift.
    ``task`` (v2, v3) sets the env (v3: the own velocity estimate in the loop) and the gate table (:data:`GATES`).
    """
    from eat_deploy.control.policy_step import ObsSpec
    from sim_twin.embodiment import Embodiment
    from sim_twin.env import Randomization
    from sim_twin.env import task as env_task
    from sim_twin.policy_io import ESTIMATOR_SOURCE

    spec = obs_spec or ObsSpec(env_task(task)[0].obs_layout)
    shapes = [s if isinstance(s, Embodiment) else Embodiment.from_sequence(s) for s in shapes]
    k = len(shapes)

    def batch(per: int):
        return [shapes[i] for i in range(k) for _ in range(per)], [slice(i * per, (i + 1) * per) for i in range(k)]

    walk = np.array([forward_speed(), 0.0, 0.0])
    emb, groups = batch(episodes)
    env_kw = {"task_name": task}
    clean = _rollout(clean_env(spec, emb, walk, seconds, seed, nthread=nthread, **env_kw), act_fns, groups)
    noisy = _rollout(v2_env(spec, emb, walk, seconds, Randomization.v2().noisy(), seed + 1, nthread,
                            V2_NOISY_OBS_NOISE, **env_kw), act_fns, groups)
    cmds = [(vx, 0.0, wz) for vx, wz in V2_TRACKING_COMMANDS for _ in range(tracking_episodes)]
    cmds += [(0.0, 0.0, 0.0)] * stand_episodes
    emb_c, groups_c = batch(len(cmds))
    command = np.tile(np.array(cmds), (k, 1))
    cond_env = v2_env(spec, emb_c, command, settle_s + window_s, Randomization.off(), seed + 2, nthread, **env_kw)
    cond = _rollout(cond_env, act_fns, groups_c, settle_s)
    out = []
    for i in range(k):
        g, gc = groups[i], groups_c[i]
        cm = command[gc]
        track = np.abs(cm[:, 0]) + np.abs(cm[:, 2]) > 0
        m = {
            "shape": shapes[i].to_list(),
            "distance_m": round(float(clean["xy"][g, 0].mean()), 3),
            "fall_rate_clean": round(float(clean["fell"][g].mean()), 3),
            "fall_rate_noisy": round(float(noisy["fell"][g].mean()), 3),
            "swing_apex_median_m": round(_group_apex(clean["gait"], g), 4),
            "stance_fraction": [round(float(v), 3) for v in clean["gait"].stance_fraction(g)],
            "vx_tracking_error_mps": round(float(np.abs(cond["vx"][gc] - cm[:, 0])[track].mean()), 3),
            "yaw_tracking_error_radps": round(float(np.abs(cond["wz"][gc] - cm[:, 2])[track].mean()), 3),
            "stand_drift_mps": round(float(np.linalg.norm(cond["vxy"][gc][~track], axis=1).mean()), 4),
            "episodes": episodes, "seconds": seconds, "task": task,
            "layout": spec.layout,
            "velocity_source": ESTIMATOR_SOURCE[cond_env.cfg.estimator] if spec.senses_lin_vel else None,
        }
        m["fail_reasons"] = v2_failures(m)
        m["pass"] = not m["fail_reasons"]
        m["score"] = v2_score(m)
        out.append(m)
    return out


def _group_apex(gait, rows: slice) -> float:
    """Median swing apex of one group's robots (the recorder keeps the apexes with their rows)."""
    apexes = [a for r, a in zip(gait.apex_rows, gait.apexes, strict=True) if rows.start <= r < rows.stop]
    return float(np.median(apexes)) if apexes else 0.0


def v2_failures(m: dict, relax: float = 1.0, falls: tuple[float, float] | None = None) -> list[str]:
    """Why a v2 gate record fails (empty: it passes); ``relax`` > 1 loosens every bound, < 1 tightens it;
    ``falls`` (clean, noisy) replaces the two fall-rate bounds (not relaxed)."""
    t = dict(GATES[m.get("task", "v2")])
    if falls is not None:
        t["max_fall_rate_clean"], t["max_fall_rate_noisy"] = (f / relax for f in falls)
    lo, hi = t["stance_fraction_range"]
    why = []
    for key, lim in (("fall_rate_clean", "max_fall_rate_clean"), ("fall_rate_noisy", "max_fall_rate_noisy"),
                     ("vx_tracking_error_mps", "max_vx_tracking_error_mps"),
                     ("yaw_tracking_error_radps", "max_yaw_tracking_error_radps"),
                     ("stand_drift_mps", "max_stand_drift_mps")):
        if m[key] > t[lim] * relax:
            why.append(f"{key} {m[key]} > {t[lim] * relax:.3g}")
    if m["swing_apex_median_m"] < t["min_swing_apex_median_m"] / relax:
        why.append(f"swing_apex_median_m {m['swing_apex_median_m']} < {t['min_swing_apex_median_m'] / relax:.3g}")
    bad = [f"{f} {v}" for f, v in zip(("FR", "FL", "HR", "HL"), m["stance_fraction"], strict=True)
           if not (lo / relax <= v <= min(hi * relax, 1.0))]
    if bad:
        why.append(f"stance_fraction outside [{lo / relax:.3g}, {min(hi * relax, 1.0):.3g}]: {', '.join(bad)}")
    return why


def v2_score(m: dict) -> float:
    """Gait quality for choosing parents and keeping the best checkpoint: each bound's share met, summed."""
    t = GATES[m.get("task", "v2")]
    lo, hi = t["stance_fraction_range"]
    stance_out = sum(max(lo - v, 0.0, v - hi) for v in m["stance_fraction"])
    return round(min(m["swing_apex_median_m"] / t["min_swing_apex_median_m"], 1.2)
                 - m["fall_rate_clean"] / t["max_fall_rate_clean"] * 0.1
                 - m["fall_rate_noisy"] / t["max_fall_rate_noisy"] * 0.1
                 - m["vx_tracking_error_mps"] / t["max_vx_tracking_error_mps"] * 0.5
                 - m["yaw_tracking_error_radps"] / t["max_yaw_tracking_error_radps"] * 0.5
                 - m["stand_drift_mps"] / t["max_stand_drift_mps"] * 0.5 - 4 * stance_out, 4)


# --- one entry point per task: what training, the root export and the check call ----------------------------
def run_gate(task: str, act_fns, shapes, episodes: int, seconds: float, seed: int, nthread: int = 1,
             obs_spec=None, screen: bool = False, dt: float = 0.005, decimation: int = 4) -> list[dict]:
    """The gate (or, with ``screen``, its cheap screen) of ``task``'s experts (``dt``, ``decimation``: v1's)."""
    if task in COMMAND_TASKS:
        if screen:
            return evaluate_v2(act_fns, shapes, SCREEN_EPISODES, SCREEN_SECONDS, seed, nthread, obs_spec,
                               tracking_episodes=1, stand_episodes=1, settle_s=1.0, window_s=2.0, task=task)
        return evaluate_v2(act_fns, shapes, episodes, seconds, seed, nthread, obs_spec, task=task)
    if screen:
        episodes, seconds = SCREEN_EPISODES, SCREEN_SECONDS
    return evaluate(act_fns, shapes, episodes=episodes, seconds=seconds, seed=seed, nthread=nthread,
                    obs_spec=obs_spec, dt=dt, decimation=decimation)


def screen_passes(m: dict) -> bool:
    """Whether a screen record is good enough to run the full gate (v1: :func:`screen_ok`)."""
    return not v2_failures(m, V2_SCREEN_RELAX, V2_SCREEN_FALLS) if m.get("task") in COMMAND_TASKS else screen_ok(m)


def gate_passes(m: dict, margin: float = 1.0) -> bool:
    """The gate passed with ``margin`` (v1: on the distance; v2: every bound tightened by ``margin``)."""
    return (not v2_failures(m, 1.0 / margin)) if m.get("task") in COMMAND_TASKS else passes_with_margin(m, margin)
