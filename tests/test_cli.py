"""The CLI as a whole: the base install runs it, a missing extra is one line, --version, --rt-priority refused."""

from __future__ import annotations

import grp
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from eat_deploy.extras import OPTIONAL_MODULES, missing_optional, suggested_extras

ROOT = Path(__file__).resolve().parent.parent
ALL_OPTIONAL = ",".join(OPTIONAL_MODULES)

#: ``python -c`` program: block the top-level modules in argv[1] (as if not installed), then run the CLI
BLOCKED_CLI = """
import importlib.abc, sys
blocked = set(filter(None, sys.argv[1].split(",")))

class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in blocked:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, NotInstalled())
sys.argv = ["eat-deploy", *sys.argv[2:]]
import eat_deploy.cli
eat_deploy.cli.main()
"""


def cli(*args: str, blocked: str = "", prefix: tuple[str, ...] = (), cwd: Path = ROOT, **kwargs):
    return subprocess.run([*prefix, sys.executable, "-c", BLOCKED_CLI, blocked, *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120, **kwargs)


def one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


# --- the base install ------------------------------------------------------------------------------
@pytest.mark.parametrize("args", [("--help",), ("run", "--help")])
def test_help_works_with_every_extra_missing(args):
    res = cli(*args, blocked=ALL_OPTIONAL)
    assert res.returncode == 0, res.stderr
    assert "Usage: eat-deploy" in res.stdout


def test_cli_and_run_help_import_no_optional_module_at_all():
    """Not even behind a try/except: the robot's CLI start-up stays free of them."""
    loaded = f"{{m for m in sys.modules if m.partition('.')[0] in {sorted(OPTIONAL_MODULES)}}}"
    code = ("import json, sys; import eat_deploy.cli as c; sys.argv = ['eat-deploy', 'run', '--help']\n"
            "try:\n    c.main()\nexcept SystemExit:\n    pass\n"
            f"print(json.dumps(sorted({loaded})))")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.strip().splitlines()[-1]) == []


def test_the_extras_table_matches_pyproject():
    """Each module's requirement is in each extra said to install it; every role extra's requirement is mapped."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    name = lambda req: re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0].lower()  # noqa: E731
    extras = {k: {name(r) for r in v} for k, v in project["optional-dependencies"].items()}
    for module, entry in OPTIONAL_MODULES.items():
        assert entry.requirement not in {name(r) for r in project["dependencies"]}, module
        for extra in entry.extras:
            assert entry.requirement in extras[extra], (module, extra)
    mapped = {entry.requirement for entry in OPTIONAL_MODULES.values()}
    for extra, requirements in extras.items():
        if extra not in ("all", "dev"):  # the others are roles: each requirement is a module of the table
            assert requirements - {"eat-deploy"} <= mapped, extra


# --- a missing extra -------------------------------------------------------------------------------
def test_a_twin_command_without_mujoco_names_the_twin_extra():
    res = cli("demo", "--seconds", "1", blocked="mujoco")
    assert res.returncode == 2
    line = one_line(res.stderr)
    assert line.startswith("error: eat-deploy demo needs MuJoCo: pip install ")
    assert "[twin]" in line


def test_a_train_command_without_torch_names_the_train_extra(tmp_path):
    (tmp_path / "data.h5").write_bytes(b"")
    res = cli("train", "--data", str(tmp_path / "data.h5"), "--out", str(tmp_path / "out"), blocked="torch",
              cwd=tmp_path)
    assert res.returncode == 2
    line = one_line(res.stderr)
    assert line.startswith("error: eat-deploy train needs PyTorch: pip install ")
    assert "[train]" in line
    assert not (tmp_path / "out").exists()


def test_a_subcommand_is_named_in_full():
    res = cli("bench", "twin", "--seconds", "0.1", blocked="mujoco")
    assert res.returncode == 2
    assert one_line(res.stderr).startswith("error: eat-deploy bench twin needs MuJoCo")


def test_a_missing_base_module_is_a_bug_with_its_traceback():
    res = cli("run", "--policy", "stand", "--embodiment", "0.3,0.2,0.2", "--lcm-url", "memq://", "--seconds", "1",
              blocked="lcm")
    assert res.returncode == 1
    assert "Traceback" in res.stderr and "No module named 'lcm'" in res.stderr
    assert "pip install" not in res.stderr


def test_a_missing_submodule_of_an_installed_extra_is_not_a_missing_extra():
    pytest.importorskip("mujoco")
    assert missing_optional(ModuleNotFoundError("No module named 'mujoco.nope'", name="mujoco.nope")) is None
    assert missing_optional(ModuleNotFoundError("No module named 'lcm'", name="lcm")) is None


def test_matplotlib_is_offered_from_the_extra_the_command_is_named_after():
    mpl = OPTIONAL_MODULES["matplotlib"]
    assert suggested_extras(mpl, ["replay"]) == ("replay",)
    assert suggested_extras(mpl, ["evolve", "run"]) == ("evolve",)
    assert suggested_extras(mpl, ["eval"]) == ("train",)
    assert set(suggested_extras(mpl, ["calibrate", "joints"])) == {"train", "evolve", "replay"}


# --- --version -------------------------------------------------------------------------------------
def test_version_prints_the_installed_version():
    res = cli("--version")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"eat-deploy {metadata.version('eat-deploy')}"


# --- --rt-priority refused -------------------------------------------------------------------------
def no_realtime_prefix() -> tuple[str, ...]:
    """A command prefix (and the rlimit below) under which SCHED_FIFO is refused, as for a normal user."""
    if os.geteuid() != 0:
        return ()
    if shutil.which("setpriv") is None:
        pytest.skip("root, and no setpriv to drop CAP_SYS_NICE")
    return ("setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice")


def no_rtprio_limit() -> None:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))


def test_run_refused_rt_priority_stops_with_one_line_naming_both_ways(tmp_path):
    log = tmp_path / "run.lcmlog"
    res = cli("run", "--rt-priority", "10", "--policy", "stand", "--embodiment", "0.3,0.2,0.2",
              "--lcm-url", "memq://", "--seconds", "1", "--log", str(log),
              prefix=no_realtime_prefix(), preexec_fn=no_rtprio_limit)
    assert res.returncode == 2
    line = one_line(res.stderr)
    assert line.startswith("error: cannot get SCHED_FIFO priority 10 (Operation not permitted): ")
    for hint in ("scripts/grant-rtprio", "setcap cap_sys_nice", "docs/robot.md#real-time-priority",
                 "never sudo -E", "--rt-priority 0"):
        assert hint in line
    assert not log.exists()  # stopped before opening anything


def test_twin_refused_rt_priority_warns_in_one_line_and_runs():
    pytest.importorskip("mujoco")
    res = cli("twin", "--rt-priority", "10", "--lcm-url", "memq://", "--free-run", "--seconds", "0.1", "--quiet",
              prefix=no_realtime_prefix(), preexec_fn=no_rtprio_limit)
    assert res.returncode == 0, res.stderr
    line = one_line(res.stderr)
    assert line.startswith("warning: cannot get SCHED_FIFO priority 10 (Operation not permitted): ")
    assert "scripts/grant-rtprio" in line and line.endswith("running at normal priority")


def test_set_realtime_priority_where_permitted_gives_sched_fifo():
    code = ("import os; from eat_deploy.realtime import set_realtime_priority as s\n"
            "print(s(10), os.sched_getscheduler(0) == os.SCHED_FIFO, os.sched_getparam(0).sched_priority)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    if res.stdout.startswith("cannot get"):
        pytest.skip("this user may not use SCHED_FIFO")
    assert res.stdout.split() == ["None", "True", "10"], res.stderr


# --- scripts/grant-rtprio --------------------------------------------------------------------------
GRANT = ROOT / "scripts" / "grant-rtprio"


def grant(*args: str):
    return subprocess.run([str(GRANT), *args], capture_output=True, text=True, timeout=30)


def test_grant_rtprio_dry_run_shows_the_rule_and_writes_nothing(tmp_path):
    group = grp.getgrgid(os.getgid()).gr_name
    res = grant("--group", group, "--priority", "50", "--dir", str(tmp_path))
    assert res.returncode == 0, res.stderr
    assert f"@{group} - rtprio 50" in res.stdout and "dry run" in res.stdout
    assert list(tmp_path.iterdir()) == []


def test_grant_rtprio_apply_writes_one_limits_rule(tmp_path):
    group = grp.getgrgid(os.getgid()).gr_name
    res = grant("--group", group, "--priority", "50", "--dir", str(tmp_path), "--apply")
    assert res.returncode == 0, res.stderr
    (written,) = tmp_path.iterdir()
    assert written.name == f"90-rtprio-{group}.conf"
    rules = [ln for ln in written.read_text().splitlines() if ln and not ln.startswith("#")]
    assert rules == [f"@{group} - rtprio 50"]
    assert written.stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize(("args", "says"), [
    (("--priority", "100"), "1-99"),
    (("--group", "no-such-group-eat"), "groupadd no-such-group-eat"),
    (("--frobnicate",), "unknown argument"),
])
def test_grant_rtprio_refuses_bad_input_in_one_line(tmp_path, args, says):
    group = grp.getgrgid(os.getgid()).gr_name
    res = grant("--group", group, "--dir", str(tmp_path), "--apply", *args)
    assert res.returncode == 2
    assert says in one_line(res.stderr)
    assert list(tmp_path.iterdir()) == []


def test_the_robot_doc_shows_the_refusal_line_and_has_the_section_it_names():
    from eat_deploy.realtime import HOWTO, refused_priority_line

    doc, anchor = HOWTO.split("#")
    text = (ROOT / doc).read_text()
    assert re.search(r"^#+ Real-time priority$", text, re.M) and anchor == "real-time-priority"
    line = refused_priority_line("cannot get SCHED_FIFO priority 50 (Operation not permitted)")
    assert f"error: {line}; or --rt-priority 0 for normal scheduling" in text
