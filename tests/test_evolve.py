"""`eat-deploy evolve`: pure session logic, the twin trial, the operator wizard (pexpect), twin auto + resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sessions import wait_for_twin_state

from eat_deploy.errors import UserError
from eat_deploy.evolve import inputs
from eat_deploy.evolve.journal import JOURNAL_NAME, Journal, read_events
from eat_deploy.evolve.session import OPTIMIZER_NAME, Session, SessionConfig
from eat_deploy.evolve.trial import TrialSpec, run_twin_trial
from sim_twin.embodiment import PAPER_STOCK

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "eat_deploy.cli", "evolve"]


def _env() -> dict:
    env = dict(os.environ, TERM="dumb", COLUMNS="120", PYTHONUNBUFFERED="1")
    env.pop("NO_COLOR", None)
    return env


def fake_distance(b) -> float:
    e = b.embodiment
    return round(max(0.0, 1.4 - 8 * abs(e.torso - 0.33) - 5 * abs(e.front_tibia - 0.22) - 5 * abs(e.hind_tibia - 0.19)),
                 4)


@pytest.fixture(scope="module")
def zero_policy(tmp_path_factory) -> Path:
    """A checkpoint whose action is always 0 (holds the default pose): machinery tests need no walker."""
    from eat_deploy.policy.expert import export_actor

    d = tmp_path_factory.mktemp("zero") / "zero"
    export_actor(d, [(np.zeros((12, 45), np.float32), np.zeros(12, np.float32))], embodiment=PAPER_STOCK,
                 extra={"note": "test policy: zero action"})
    return d


# --- operator input -----------------------------------------------------------------------------------
def test_parse_result():
    assert inputs.parse_result("0.42") == inputs.ResultInput("done", 0.42)
    assert inputs.parse_result(" 0.42 m ").result_m == 0.42
    assert inputs.parse_result("w") == inputs.ResultInput("done", 1.5, walked_through=True)
    assert inputs.parse_result("1.5").walked_through
    assert inputs.parse_result("f fell at the edge") == inputs.ResultInput("failed", reason="fell at the edge")
    assert inputs.parse_result("failed: E-stop").reason == "E-stop"
    assert inputs.parse_result("r").kind == "rerun" and inputs.parse_result("s").kind == "skip"
    assert inputs.parse_result("quit").kind == "quit"
    for bad, msg in (("0,4x", "not a distance"), ("-0.1", "cannot be negative"), ("2.3", "past the 1.5 m cap"),
                     ("f", "needs a reason"), ("", "type the result"), ("u", "undo is offered")):
        with pytest.raises(inputs.InputError, match=msg):
            inputs.parse_result(bad)


def test_parse_build_and_lengths():
    from calibration.parts import load_catalogue

    assert inputs.parse_build_choice(" Y ") == "y" and inputs.parse_build_choice("undo") == "u"
    with pytest.raises(inputs.InputError, match="not understood: 'yy'") as err:
        inputs.parse_build_choice("yy")
    assert "q (quit, resume later)" in str(err.value) and "((" not in str(err.value) and "))" not in str(err.value)
    tube = load_catalogue().tube("T22")
    assert inputs.parse_measured("", tube, 0.22) == 0.22
    assert inputs.parse_measured("0.2213", tube, 0.22) == 0.2213
    with pytest.raises(inputs.InputError, match="more than 10 mm"):
        inputs.parse_measured("221", tube, 0.22)
    assert inputs.parse_choice("retry", inputs.RETRY_CHOICES) == "r" and inputs.parse_choice("no", inputs.PARTS_CHOICES)
    # the result prompt offers only what parse_result takes: no bare 'm'
    offered = inputs.RESULT_PROMPT.rstrip("> ").replace(" or ", ", ").split(", ")
    assert offered[0].startswith("metres past the edge") and "m" not in offered
    for word in offered[1:]:
        if word != "f REASON":
            inputs.parse_result(word)
    inputs.parse_result("f REASON")
    with pytest.raises(inputs.InputError, match="not a distance"):
        inputs.parse_result("m")


# --- session logic (no terminal) ------------------------------------------------------------------------
def _run(s: Session, n: int, undo_after: int | None = None) -> list[tuple]:
    seq = []
    for i in range(n):
        b, x, _ = s.suggest()
        s.record_build(b, x)
        s.record_result("done", fake_distance(b))
        seq.append(b.x)
        if undo_after is not None and i == undo_after:
            s.undo()
    return seq


def test_resume_is_exact_from_pickle_and_from_journal(tmp_path):
    cfg = lambda: SessionConfig(mode="twin", controller="x", seed=3, iterations=10, n_initial_points=2)  # noqa: E731
    ref = Session(tmp_path / "ref", cfg())
    ref_seq = _run(ref, 5, undo_after=2)
    # the same session interrupted after every trial, alternately resumed from the pickle and without it
    d = tmp_path / "cut"
    seq = []
    for i in range(5):
        s = Session(d, cfg())
        if i % 2 and (d / OPTIMIZER_NAME).exists():
            (d / OPTIMIZER_NAME).unlink()  # crash between the journal append and the pickle write
        seq += _run(s, 1, undo_after=0 if i == 2 else None)
    assert seq == ref_seq
    a, b = Session(d, readonly=True).status(), ref.status()
    assert [t["x"] for t in a["trials"]] == [t["x"] for t in b["trials"]]
    assert [t["status"] for t in a["trials"]] == ["done"] * 2 + ["undone"] + ["done"] * 2
    assert Session(d, cfg()).suggest()[1] == ref.suggest()[1]
    # the optimiser holds exactly the active trials, as built
    opt = Session(d, cfg())._load_opt()
    assert [tuple(x) for x in opt.Xi] == [tuple(t["x"]) for t in a["trials"] if t["status"] == "done"]


def test_as_built_is_told_and_skip_moves_on(tmp_path):
    s = Session(tmp_path / "s", SessionConfig(seed=0, iterations=5))
    b, x, _ = s.suggest()
    s.skip(b)
    b2, x2, _ = s.suggest()
    assert x2 != x
    built = s.space.as_built(s.space.index_of("T20", "T19", ["S10", "S10", "S10"]), spacer_ids=["S10"] * 3,
                             front_measured_m=0.2011)
    s.record_build(built, x2)
    s.record_result("failed", reason="fell at the edge")
    st = s.status()
    t = st["trials"][0]
    assert t["suggested_x"] == list(x2) and t["x"] == list(built.x)
    assert t["embodiment"] == [0.3, 0.2011, 0.19] and t["status"] == "failed" and t["result_m"] is None
    assert st["skipped"][0]["x"] == list(x)
    assert [tuple(v) for v in s._load_opt().Xi] == [built.x] and s._load_opt().yi == [0.0]


def test_pending_build_survives_and_settings_must_match(tmp_path):
    d = tmp_path / "s"
    s = Session(d, SessionConfig(seed=1, iterations=3))
    b, x, _ = s.suggest()
    s.record_build(b, x)
    s2 = Session(d, expect={"seed": 1})
    b2, x2, resumed = s2.suggest()
    assert resumed and b2.x == b.x and s2.pending.index == 1
    with pytest.raises(UserError, match="undo"):
        s2.undo()
    with pytest.raises(UserError, match=r"seed \(session: 1, now: 2\)"):
        Session(d, expect={"seed": 2})
    with pytest.raises(UserError, match="no evolution session"):
        Session(tmp_path / "none", readonly=True)


def test_torn_journal_line_is_ignored_and_repaired(tmp_path):
    p = tmp_path / JOURNAL_NAME
    j = Journal(p)
    j.append("session", config={})
    with open(p, "ab") as f:
        f.write(b'{"event": "result", "ind')  # power loss mid-write
    assert [e["event"] for e in read_events(p)] == ["session"]
    Journal(p).append("skip", x=[0, 0, 0])
    assert [e["event"] for e in read_events(p)] == ["session", "skip"]
    p.write_bytes(p.read_bytes().replace(b'"skip"', b'"skip') + b'{"event": "x"}\n')
    with pytest.raises(UserError, match="line 2 is not a JSON event"):
        read_events(p)


def test_status_never_changes_the_session(tmp_path):
    d = tmp_path / "s"
    s = Session(d, SessionConfig(seed=0, iterations=4))
    _run(s, 2)
    (d / OPTIMIZER_NAME).unlink()
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    out = subprocess.run(CLI + ["--session", str(d), "--status", "--json"], capture_output=True, text=True,
                         timeout=120, env=_env(), cwd=ROOT)
    assert out.returncode == 0, out.stderr
    st = json.loads(out.stdout)
    assert [t["index"] for t in st["trials"]] == [1, 2] and st["best"]["result_m"] == max(
        t["result_m"] for t in st["trials"])
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before


# --- the twin trial ---------------------------------------------------------------------------------------
class _Raises:
    name, config = "raises", {}

    def reset(self, embodiments):
        self.e = embodiments

    def act(self, obs):
        raise RuntimeError("boom")


class _NaN(_Raises):
    def act(self, obs):
        return np.full((1, 12), np.nan, np.float32)


def test_twin_trial_outcomes(zero_policy):
    from eat_deploy.policy.base import load_policy

    spec = TrialSpec(max_seconds=0.5, repeats=1)
    out = run_twin_trial(load_policy(zero_policy), PAPER_STOCK, spec)
    assert out.status == "done" and out.result_m == 0.0 and not out.walked_through and not out.fell
    assert out.seconds == pytest.approx(0.5)
    spec2 = TrialSpec(max_seconds=0.2, repeats=2)
    assert spec2.starts() == [0.5, 0.575]
    out = run_twin_trial(load_policy(zero_policy), PAPER_STOCK, spec2)
    assert out.result_m == 0.0 and [e["start_before_edge_m"] for e in out.episodes] == [0.5, 0.575]
    with pytest.raises(ValueError, match="repeats"):
        TrialSpec(repeats=0)
    p = _Raises()
    out = run_twin_trial(p, PAPER_STOCK, spec)
    assert out.status == "failed" and "RuntimeError: boom" in out.reason and p.e == [PAPER_STOCK]
    assert "non-finite" in run_twin_trial(_NaN(), PAPER_STOCK, spec).reason


# --- the real terminal program ---------------------------------------------------------------------------------
def _spawn(args, timeout=90):
    pexpect = pytest.importorskip("pexpect")
    return pexpect.spawn(CLI[0], CLI[1:] + args, encoding="utf-8", dimensions=(40, 120), env=_env(), cwd=str(ROOT),
                         timeout=timeout)


BUILD = "Build it, then:"


@pytest.mark.timeout(300)
def test_operator_session_with_typo_undo_kill_and_resume(tmp_path):
    import pexpect

    d = tmp_path / "op"
    args = ["--session", str(d), "--iterations", "3", "--seed", "0"]
    child = _spawn(args)
    child.expect(BUILD)
    child.sendline("yy")  # typo at the build prompt
    child.expect("rejected: not understood: 'yy'")
    child.expect(BUILD)
    child.sendline("y")
    child.expect("result of trial 1")
    child.sendline("0.3")
    child.expect("recorded trial 1: 0.30 m")
    child.expect(BUILD)
    child.sendline("y")
    child.expect("result of trial 2")
    child.sendline("0,4x")  # typo in the result
    child.expect("rejected: not a distance: '0,4x'")
    child.expect("result of trial 2")
    child.sendline("0.4")
    child.expect("recorded trial 2: 0.40 m")
    child.expect(BUILD)
    child.sendline("u")
    child.expect("undone: trial 2")
    child.expect(BUILD)
    child.sendline("y")
    child.expect("result of trial 3")
    built = [e for e in read_events(d / JOURNAL_NAME) if e["event"] == "build"][-1]
    child.kill(signal.SIGKILL)  # power loss with trial 3 built but not measured
    child.wait()
    assert not child.isalive()

    child = _spawn(args)
    child.expect("resuming: 2 trial")
    child.expect("trial 3 was built")
    child.expect("result of trial 3")
    child.sendline("0.5")
    child.expect("recorded trial 3: 0.50 m")
    child.expect(BUILD)
    child.sendline("m")
    child.expect("measured front tube")
    child.sendline("")
    child.expect("measured hind tube")
    child.sendline("2")
    child.expect("rejected: tube T19: 2 m is more than 10 mm")
    child.expect("measured hind tube")  # asked again (what was typed before the prompt is discarded)
    child.sendline("")
    child.expect("result of trial 4")
    child.sendline("f fell at the edge")
    child.expect("finished: trial budget reached")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0

    st = json.loads(subprocess.run(CLI + ["--session", str(d), "--status", "--json"], capture_output=True, text=True,
                                   timeout=120, env=_env(), cwd=ROOT, check=True).stdout)
    assert [(t["index"], t["status"], t["result_m"]) for t in st["trials"]] == [
        (1, "done", 0.3), (2, "undone", 0.4), (3, "done", 0.5), (4, "failed", None)]
    assert st["trials"][2]["x"] == built["x"]  # the resumed trial is the one that was built
    assert st["trials"][3]["reason"] == "fell at the edge"
    assert st["best"]["index"] == 3 and st["finished"] and st["pending"] is None
    events = read_events(d / JOURNAL_NAME)
    assert [e["index"] for e in events if e["event"] == "result"] == [1, 2, 3, 4]  # nothing lost or duplicated
    assert (d / "convergence.png").stat().st_size > 1000 and "Trial 3: **0.50 m**" in (d / "report.md").read_text()


@pytest.mark.timeout(300)
def test_twin_auto_killed_after_two_trials_then_resumed(tmp_path, zero_policy):
    d = tmp_path / "tw"
    args = ["--twin", "--auto", "--policy", str(zero_policy), "--session", str(d), "--iterations", "4",
            "--seed", "0", "--max-seconds", "0.3", "--repeats", "1"]
    proc = subprocess.Popen(CLI + args, env=_env(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline:
        if sum(e["event"] == "result" for e in read_events(d / JOURNAL_NAME)) >= 2:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    n_before = sum(e["event"] == "result" for e in read_events(d / JOURNAL_NAME))
    assert 2 <= n_before < 4
    out = subprocess.run(CLI + args + ["--json"], capture_output=True, text=True, timeout=180, env=_env(), cwd=ROOT)
    assert out.returncode == 0, out.stderr
    st = json.loads(subprocess.run(CLI + ["--session", str(d), "--status", "--json"], capture_output=True, text=True,
                                   timeout=120, env=_env(), cwd=ROOT, check=True).stdout)
    done = [t for t in st["trials"] if t["status"] == "done"]
    assert len(done) == 4 and len({tuple(t["x"]) for t in done}) == 4
    assert [t["index"] for t in st["trials"]] == [1, 2, 3, 4]
    assert all(t["result_m"] == 0.0 and t["seconds"] == pytest.approx(0.3) for t in done)
    assert len({t["policy"] for t in done}) == 1  # the weights' fingerprint is recorded with every trial
    assert (d / "convergence.png").stat().st_size > 1000 and (d / "report.md").exists()
    # a finished session started again changes nothing and says so
    again = subprocess.run(CLI + args, capture_output=True, text=True, timeout=120, env=_env(), cwd=ROOT)
    assert again.returncode == 0 and "finished" in again.stdout
    assert sum(e["event"] == "result" for e in read_events(d / JOURNAL_NAME)) == 4


@pytest.mark.timeout(300)
def test_compare_writes_only_its_section(tmp_path, zero_policy):
    md = tmp_path / "results.md"
    md.write_text("# Results\n\n## Someone else's section\n\nkeep me\n")
    args = [*CLI, "compare", "--policy", str(zero_policy), "--out", str(tmp_path / "cmp"), "--iterations", "2",
            "--max-seconds", "0.2", "--results-md", str(md), "--json"]
    for _ in range(2):  # the second run resumes the finished sessions and rewrites the section in place
        out = subprocess.run(args, capture_output=True, text=True, timeout=180, env=_env(), cwd=ROOT)
        assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["policies"]["zero"][0]["curve"] == [0.0, 0.0]
    text = md.read_text()
    assert text.startswith("# Results\n\n## Someone else's section\n\nkeep me\n")
    assert text.count("## Evolution") == 1 and "cmp/compare.png" in text
    assert (tmp_path / "cmp" / "compare.png").exists()
    # inside a hand-written Evolution section the table goes before its end marker; the prose stays
    md.write_text("# Results\n\n<!-- evolution:begin -->\n## Evolution\n\nprose\n<!-- evolution:end -->\n\n## Next\n")
    out = subprocess.run(args, capture_output=True, text=True, timeout=180, env=_env(), cwd=ROOT)
    assert out.returncode == 0, out.stderr
    text = md.read_text()
    assert text.startswith("# Results\n\n<!-- evolution:begin -->\n## Evolution\n\nprose\n")
    assert text.index("evolution-compare:end") < text.index("<!-- evolution:end -->") < text.index("## Next")
    assert text.count("## Evolution") == 1


def test_wizard_hardware_launch_path_without_a_tty(tmp_path):
    """The thin UI with scripted answers: launch `eat-deploy run` (faked), re-run, then the result."""
    from rich.console import Console

    from eat_deploy.evolve.trial import hardware_run_command, launch_hardware_run
    from eat_deploy.evolve.wizard import Wizard, write_trial_files

    s = Session(tmp_path / "hw", SessionConfig(seed=0, iterations=1, controller="eat"))
    launched = []

    def launcher(session, build, index):
        morph, log = write_trial_files(session, build, index)
        assert json.loads(morph.read_text())["embodiment"] == build.embodiment.to_list()
        cmd = hardware_run_command(morph, log, session.config.controller, 15)
        assert cmd[3:] == ["run", "--morphology", str(morph), "--log", str(log), "--force", "--json",
                           "--allow-extrapolation", "--policy", "eat", "--seconds", "15"]
        fake = [sys.executable, "-c", "import sys; print('standing', file=sys.stderr); "
                "print('{\"distance_m\": 1.1, \"fell\": false, \"policy_steps\": 50}')"]
        tail: list[str] = []
        code, summary = launch_hardware_run(fake, stderr_tail=tail)
        assert tail == ["standing\n"]
        launched.append(index)
        return {**summary, "exit_code": code, "log": str(log)}

    answers = iter(["m", "0.2301", "", "y", "r", "y", "1.7", "0.9"])
    console = Console(file=open(os.devnull, "w"), record=True, width=120)  # noqa: SIM115
    out = Wizard(s, console, ask=lambda prompt: next(answers), hardware_launcher=launcher).run()
    assert out == "finished" and launched == [1, 1]
    text = console.export_text()
    assert "odometry distance 1.1 m" in text and "re-running trial 1" in text and "past the 1.5 m cap" in text
    t = s.status()["trials"][0]
    assert t["result_m"] == 0.9 and t["parts"]["front_tube_measured_m"] == 0.2301
    assert t["run"]["distance_m"] == 1.1
    trial_dir = s.dir / "trials" / "001"
    assert sorted(f.name for f in trial_dir.glob("run-*.lcm")) == ["run-1.lcm", "run-2.lcm"]  # r keeps the first
    assert t["run"]["log"] == str(trial_dir / "run-2.lcm")  # the trial's attempt
    assert [a["log"] for a in t["attempts"]] == [str(trial_dir / "run-1.lcm"), str(trial_dir / "run-2.lcm")]
    events = read_events(s.dir / JOURNAL_NAME)
    assert [e["event"] for e in events] == ["session", "build", "rerun", "result", "finish"]
    assert "run-1.lcm" in events[2]["reason"]


def test_trial_command_json(zero_policy):
    out = subprocess.run(CLI + ["trial", "--policy", str(zero_policy), "--step-height", "0.05,0.1",
                                "--max-seconds", "0.2", "--repeats", "1", "--json"], capture_output=True, text=True,
                         timeout=120, env=_env(), cwd=ROOT)
    assert out.returncode == 0, out.stderr
    rows = [r for r in map(json.loads, out.stdout.splitlines()) if "summary" not in r]
    assert [(r["step_height"], r["status"], r["result_m"]) for r in rows] == [(0.05, "done", 0.0), (0.1, "done", 0.0)]
    assert rows[0]["embodiment"] == [0.3, 0.2, 0.2]


def test_stop_rules(tmp_path):
    hw = Session(tmp_path / "hw", SessionConfig(mode="hardware", iterations=5))
    b, x, _ = hw.suggest()
    hw.record_build(b, x)
    hw.record_result("done", 1.5, walked_through=True)
    assert hw.finished and hw.stop_reason() == "cap"  # the paper's rule on the robot
    tw = Session(tmp_path / "tw", SessionConfig(mode="twin", controller="x", iterations=2))
    for v in (1.5, 0.2):
        assert not tw.finished
        b, x, _ = tw.suggest()
        tw.record_build(b, x)
        tw.record_result("done", v)
    st = tw.status()  # the twin runs its whole budget (equal-length curves); the cap trial is reported
    assert tw.finished and st["stop_reason"] == "budget" and st["trials_to_cap"] == 1
    assert Session(tmp_path / "tw", iterations=3, stop_at_cap=True).stop_reason() == "cap"


def test_discarded_build_is_not_suggested_again(tmp_path):
    s = Session(tmp_path / "s", SessionConfig(seed=0, iterations=3))
    b, x, _ = s.suggest()
    s.record_build(b, x)
    s.discard("tube T23 is bent")
    b2, x2, _ = s.suggest()
    assert x2 != x and s.next_index == 1
    assert Session(tmp_path / "s").suggest()[1] == x2  # the same after a resume
    assert s.status()["skipped"] == [{"x": list(x), "embodiment": b.embodiment.to_list(), "reason": "tube T23 is bent"}]


def test_one_writer_per_session(tmp_path):
    d = tmp_path / "s"
    s = Session(d, SessionConfig(seed=0), lock=True)
    with pytest.raises(UserError, match="in use by another"):
        Session(d, lock=True)
    assert Session(d, readonly=True).status()["trials"] == []  # --status still reads
    s._lock_file.close()
    Session(d, lock=True)


@pytest.mark.netns
@pytest.mark.timeout(240)
def test_hardware_wizard_starts_eat_deploy_run_against_the_twin(tmp_path, netns_url):
    """The real TTY path of --launch-run: the wizard starts `eat-deploy run` (here against the twin and a real
    `eat-deploy guard`, as on the robot, over udpm inside the private namespace), the operator gives go with
    Enter, then types the result."""
    import pexpect

    from eat_deploy.policy.base import bundled_names

    if "ppo-single" not in bundled_names():
        pytest.skip("needs the bundled ppo-single policy")
    d = tmp_path / "hw"
    env = dict(_env(), LCM_DEFAULT_URL=netns_url)
    # real-time priority, as in the loopback tests: a normal-priority twin on the loaded 2-core CI machine stalls
    twin = subprocess.Popen([sys.executable, "-m", "eat_deploy.cli", "twin", "--embodiment", "0.32,0.23,0.24",
                             "--seconds", "120", "--quiet", "--rt-priority", "10"], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def start_guard():
        return subprocess.Popen([sys.executable, "-m", "eat_deploy.cli", "guard", "--no-gamepad", "--seconds", "120",
                                 "--rt-priority", "10"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)

    guard = start_guard()
    try:
        wait_for_twin_state(netns_url, twin)
        child = pexpect.spawn(CLI[0], CLI[1:] + ["--session", str(d), "--iterations", "1", "--seed", "0",
                                                "--policy", "ppo-single", "--launch-run", "--run-seconds", "2"],
                              encoding="utf-8", dimensions=(40, 120), env=env, cwd=str(ROOT), timeout=90)
        child.expect(BUILD)  # seed 0 suggests (0.32, 0.23, 0.24) first, the twin's shape
        child.sendline("y")
        for attempt in range(3):
            child.expect("start eat-deploy run")
            child.sendline("y")
            if child.expect(["press Enter", "r retry"]) == 0:
                break
            # `run` stopped before its policy started (not a trial): only a VM stall earns a retry (run's stale
            # state, or the guard's stop on it: a guard that took over damps until it is restarted, as on the robot)
            assert attempt < 2 and ("stale" in child.before or "guard" in child.before), child.before
            if "guard" in child.before:
                guard.terminate()
                guard.wait(30)
                guard = start_guard()
                time.sleep(2)
            child.sendline("r")
        child.sendline("")
        child.expect(r"eat-deploy run: exit 0, odometry distance")
        child.expect("result of trial 1")
        child.sendline("0.61")
        child.expect("finished")
        child.expect(pexpect.EOF)
    finally:
        guard.terminate()
        guard.wait(30)
        twin.terminate()
        twin.wait(30)
    t = Session(d, readonly=True).status()["trials"][0]
    assert t["embodiment"] == [0.32, 0.23, 0.24] and t["result_m"] == 0.61
    assert t["run"]["exit_code"] == 0 and t["run"]["embodiment"] == [0.32, 0.23, 0.24]
    assert json.loads((d / "trials" / "001" / "morphology.json").read_text())["parts"]["FR"] == "T23"
    assert Path(t["run"]["log"]).parent == d / "trials" / "001" and Path(t["run"]["log"]).stat().st_size > 0


# --- the operator's terminal: each fix tried as an operator would ------------------------------------------------
def _flat(child) -> str:
    return " ".join((child.before or "").split())


def _wrapped(text: str) -> str:
    """A pattern for ``text`` as the terminal shows it: wrapped at any space."""
    import re

    return r"\s+".join(re.escape(word) for word in text.split())


@pytest.mark.timeout(300)
def test_operator_undo_other_parts_result_prompt_and_ctrl_c(tmp_path):
    """On a real terminal: 'u' before any result is refused and asked again; 'e' shows the other parts' build sheet
    and asks before the trial ('n' goes back, 'y' starts it); the result prompt offers only what it takes; Ctrl-C
    prints the resume hint that 'q' prints and exits 130, and the resume returns to the open build."""
    import pexpect

    d = tmp_path / "op"
    args = ["--session", str(d), "--iterations", "2", "--seed", "0", "--policy", "eat"]
    child = _spawn(args)
    child.expect(BUILD)
    child.sendline("u")
    child.expect("rejected: nothing to undo: no trial has a result yet")
    child.expect(BUILD)
    child.sendline("e")
    child.expect("parts fitted")
    child.sendline("T15 T20 S10+S10+S10")
    child.expect(_wrapped("these parts? y start the trial / e enter again / n back to the suggestion >"))
    sheet = _flat(child)
    assert "T15" in sheet and "0.300, 0.150, 0.200" in sheet
    assert "outside eat's training range (front_tibia 0.150 not in [0.200, 0.300])" in sheet
    assert "Start eat-deploy run with --allow-extrapolation" in sheet
    child.sendline("n")  # back to the suggestion: nothing is built yet
    child.expect(BUILD)
    assert "0.320, 0.230, 0.240" in _flat(child)
    assert [e["event"] for e in read_events(d / JOURNAL_NAME)] == ["session"]
    child.sendline("e")
    child.expect("parts fitted")
    child.sendline("T15 T20 S10+S10+S10")
    child.expect("these parts")
    child.sendline("e")  # a typo noticed on the sheet: enter them again
    child.expect("parts fitted")
    child.sendline("T15 T19 S10+S10+S10")
    child.expect("these parts")
    child.sendline("y")
    child.expect(_wrapped("result of trial 1: metres past the edge (e.g. 0.42), w, f REASON, r, s or q >"))
    child.sendintr()
    child.expect("interrupted: everything so far is saved in")
    child.expect(_wrapped("run the same command to resume"))
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 130
    s = Session(d, readonly=True)
    assert s.pending is not None and s.pending.build.parts()["FR"] == "T15" and s.pending.build.parts()["HR"] == "T19"
    assert not s.trials

    child = _spawn(args)
    child.expect("trial 1 was built")
    child.expect("result of trial 1")
    child.sendline("q")
    child.expect("quit: everything so far is saved in")  # the same hint as Ctrl-C's
    child.expect(_wrapped("run the same command to resume"))
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0


@pytest.mark.timeout(300)
def test_keys_typed_while_a_trial_runs_answer_nothing(tmp_path, zero_policy):
    """A 'q' (and Enter) typed while the twin trial runs is discarded before the next prompt: that prompt waits for
    a key typed after it is shown."""
    import pexpect

    d = tmp_path / "tw"
    child = _spawn(["--twin", "--policy", str(zero_policy), "--session", str(d), "--iterations", "3", "--seed", "0",
                    "--max-seconds", "10", "--repeats", "1"])
    twin_prompt = "Run it in the twin\\?"
    child.expect(twin_prompt)
    child.sendline("y")
    child.expect("trial 1: twin running")
    child.sendline("q")  # typed during the trial
    child.expect("trial 1: 0.00 m past the edge")
    child.expect(twin_prompt)
    assert child.expect(["quit:", "rejected", pexpect.TIMEOUT], timeout=2) == 2  # the stray key answered nothing
    child.sendline("q")
    child.expect("quit: everything so far is saved")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0
    assert [e["event"] for e in read_events(d / JOURNAL_NAME)] == ["session", "build", "result"]


def _attempt_prompts(child, n: int) -> None:
    child.expect(BUILD)
    child.sendline("y")
    for k in range(n):
        child.expect("start eat-deploy run for this build now")
        child.sendline("y")
        child.expect(_wrapped("r retry / s skip (discard this build) / q quit >"))
        if k < n - 1:
            child.sendline("r")


@pytest.mark.timeout(300)
@pytest.mark.parametrize("why", ["usage error", "refused"])
def test_a_run_that_does_not_start_is_not_a_trial(tmp_path, why):
    """run stops before its policy starts: a usage error (exit 2: a policy that does not exist), or a refusal
    (exit 3: no robot state, here memq:// where nothing publishes). The wizard says why, with run's exit code, and
    offers retry or skip; each attempt keeps its log; nothing reaches the journal as a result, nor the optimiser."""
    import pexpect
    from wizard_driver import wizard_argv

    d = tmp_path / "hw"
    evolve_args = ["--session", str(d), "--iterations", "2", "--seed", "0", "--launch-run", "--run-seconds", "2"]
    if why == "usage error":
        argv = [*CLI, *evolve_args, "--policy", "no-such-policy"]
        expected = "error: no policy named or at 'no-such-policy'"
        code = 2
    else:
        argv = wizard_argv(["--no-guard", "--yes", "--lcm-url", "memq://", "--wait-timeout", "0.3",
                            "--rt-priority", "0"], [*evolve_args, "--policy", "eat"])
        expected = "no fresh state within 0.3 s"
        code = 3
    child = pexpect.spawn(argv[0], argv[1:], encoding="utf-8", dimensions=(40, 200), env=_env(), cwd=str(ROOT),
                          timeout=90)
    first = Session(tmp_path / "probe", SessionConfig(seed=0, iterations=2)).suggest()[1]
    _attempt_prompts(child, 2)  # a retry, refused again
    said = _flat(child)
    assert f"eat-deploy run did not start trial 1: {expected}" in said and f"(exit {code})" in said
    assert "this is not a trial, nothing is recorded" in said and "type the distance" not in said
    child.sendline("s")
    child.expect("discarded the build of trial 1")
    child.expect(BUILD)  # the optimiser's next build, for trial 1 again
    assert "Trial 1: build sheet" in _flat(child)
    child.sendline("q")
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0
    events = read_events(d / JOURNAL_NAME)
    assert [e["event"] for e in events] == ["session", "build", "rerun", "discard"]
    assert f"(exit {code})" in events[2]["reason"] and expected in events[3]["reason"]
    s = Session(d, readonly=True)
    assert s.trials == [] and s.pending is None and s.skipped[0]["x"] == list(first)
    assert s._load_opt().Xi == []  # the optimiser learnt nothing
    assert sorted(f.name for f in (d / "trials" / "001").glob("run-*.lcm")) == ["run-1.lcm", "run-2.lcm"]
