"""Expert datasets: collection round trip, resume, and schema validation on open."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from eat_deploy.data.dataset import DatasetError, open_dataset
from eat_deploy.errors import UserError
from eat_deploy.learning.collect import collect
from eat_deploy.learning.experts.registry import shape_name, write_manifest
from eat_deploy.policy.expert import export_actor
from sim_twin.embodiment import Embodiment
from sim_twin.policy_io import OBS_DIM

SHAPES = [Embodiment(0.3, 0.2, 0.2), Embodiment(0.2, 0.3, 0.25)]
SPEC = ";".join(str(e) for e in SHAPES)


@pytest.fixture(scope="module")
def experts(tmp_path_factory):
    """Two small random-weight 'experts' (the schema, not the gait, is under test)."""
    d = tmp_path_factory.mktemp("experts")
    rng = np.random.default_rng(0)
    rows = []
    for e in SHAPES:
        dims = (OBS_DIM, 32, 12)
        layers = [(rng.normal(0, 0.05, (dims[i + 1], dims[i])).astype(np.float32), np.zeros(dims[i + 1], np.float32))
                  for i in range(2)]
        name = shape_name(e.to_list())
        export_actor(d / name, layers, embodiment=e, extra={})
        rows.append({"name": name, "shape": e.to_list(), "checkpoint": name + "/", "pass": False, "gate": {}})
    write_manifest(d, {"version": 1, "experts": rows})
    return d


def test_round_trip_and_resume(experts, tmp_path):
    out = tmp_path / "d.h5"
    res = collect(experts, SPEC, 2, out, envs_per_shape=2, seconds=0.4, nthread=1)
    assert res["trajectories"] == [2, 2]
    with open_dataset(out) as ds:
        arr = ds.arrays()
        n = ds.num_steps
        assert arr["observations"].shape == (n, OBS_DIM) and arr["actions"].shape == (n, 12)
        assert ds.num_trajectories == 4 and ds.attrs["complete"] is True or ds.attrs["complete"] == 1
        assert ds.attrs["obs_layout"]["obs_dim"] == OBS_DIM
        assert ds.attrs["expert_ids"] == [shape_name(e.to_list()) for e in SHAPES]
        assert ds.attrs["dt"] == 0.005 and ds.attrs["decimation"] == 4
        assert ds.attrs["command"] == [0.5, 0.0, 0.0]
        trajs = list(ds.trajectories())
        for t in trajs:
            # every trajectory ends in a terminal or a time-out, and only there
            end = t.terminals | t.timeouts
            assert end[-1] and not end[:-1].any()
            np.testing.assert_allclose(t.embodiment, np.tile(SHAPES[t.shape_id].as_array(), (len(t.rewards), 1)))
        # the first observation of an episode has zero previous action
        assert np.all(trajs[0].observations[0, 33:45] == 0)
        first = arr["observations"].copy()
    # resume: ask for 3 per shape, keep what is there
    res = collect(experts, SPEC, 3, out, envs_per_shape=2, seconds=0.4, nthread=1)
    with open_dataset(out) as ds:
        assert ds.num_trajectories == 6
        np.testing.assert_array_equal(ds["observations"][: len(first)], first)
        counts = np.bincount(ds["traj_shape_id"][...])
        assert counts.tolist() == [3, 3]
    # resuming with other shapes is refused with a clear error
    with pytest.raises(DatasetError, match="cannot resume"):
        collect(experts, str(SHAPES[0]), 3, out, nthread=1)


def test_collect_json_is_the_summary_alone_on_stdout(experts, tmp_path):
    """`collect --json`: one JSON object on stdout (the progress bar is on stderr); without it, one line."""
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    out = tmp_path / "c.h5"
    args = ["collect", "--experts", str(experts), "--shapes", SPEC, "--trajectories", "1", "--out", str(out),
            "--seconds", "0.1", "--envs-per-shape", "1", "--threads", "1"]
    r = CliRunner().invoke(app, [*args, "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["out"] == str(out) and res["trajectories"] == [1, 1] and res["shapes"] == 2
    with open_dataset(out) as ds:
        assert ds.num_trajectories == 2 and ds.num_steps == res["stored_steps"]
    r = CliRunner().invoke(app, [*args, "--trajectories", "2"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith(f"{out}: 2 shapes x 2 trajectories") and len(r.stdout.splitlines()) == 1


def test_collect_refuses_an_unwritable_out_before_rolling_out(experts, tmp_path):
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    (tmp_path / "d.h5").mkdir()
    r = CliRunner().invoke(app, ["collect", "--experts", str(experts), "--shapes", SPEC, "--out",
                                 str(tmp_path / "d.h5")])
    assert getattr(r.exception, "exit_code", None) == 2
    assert str(r.exception) == f"cannot write the dataset to {tmp_path / 'd.h5'}: it is a folder"


def test_missing_expert_is_a_user_error(experts, tmp_path):
    with pytest.raises(UserError, match="no expert"):
        collect(experts, "0.4,0.3,0.3", 1, tmp_path / "x.h5")


def _valid_file(experts, tmp_path):
    out = tmp_path / "v.h5"
    collect(experts, str(SHAPES[0]), 1, out, envs_per_shape=1, seconds=0.1, nthread=1)
    return out


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda h: h.attrs.__setitem__("format", "d4rl"), "not an eat-deploy"),
        (lambda h: h.attrs.__setitem__("format_version", 99), "version 99"),
        (lambda h: h.attrs.__setitem__("obs_layout", json.dumps({"obs_version": 0})), "layout version"),
        (lambda h: h.__delitem__("actions"), "'actions' missing"),
        (lambda h: h.attrs.__delitem__("expert_ids"), "expert_ids"),
        (lambda h: h["traj_length"].__setitem__(0, 1), "does not tile"),
    ],
)
def test_schema_validation(experts, tmp_path, damage, message):
    out = _valid_file(experts, tmp_path)
    with h5py.File(out, "a") as h:
        damage(h)
    with pytest.raises(DatasetError, match=message):
        open_dataset(out)


def test_not_hdf5_or_missing(tmp_path):
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="HDF5"):
        open_dataset(tmp_path / "junk.h5")
    with pytest.raises(DatasetError, match="no such"):
        open_dataset(tmp_path / "none.h5")


def test_an_interrupted_collect_says_how_to_resume(experts, tmp_path):
    """Ctrl-C of a real collection: exit 130, one line with the command that resumes it (the same one, without
    --overwrite), and the file holds whole trajectories only."""
    import signal

    from interrupting import interrupt_when

    out = tmp_path / "c.h5"
    args = ["collect", "--experts", str(experts), "--shapes", SPEC, "--trajectories", "5000", "--out", str(out),
            "--seconds", "0.2", "--envs-per-shape", "1", "--threads", "1", "--overwrite"]

    def under_way(_err: str) -> bool:  # the writer holds the file open (HDF5 locks it): by its size
        return out.exists() and out.stat().st_size > 100_000

    rc, stdout, stderr = interrupt_when(args, under_way, signal.SIGINT)
    assert rc == 130 and stdout == "", stderr
    last = stderr.strip().splitlines()[-1]
    assert last == ("interrupted: resume with eat-deploy collect --experts " + f"{experts} --shapes '{SPEC}' "
                    f"--trajectories 5000 --out {out} --seconds 0.2 --envs-per-shape 1 --threads 1"), stderr
    assert "Traceback" not in stderr
    with open_dataset(out) as ds:  # consistent: every stored trajectory whole
        assert ds.num_trajectories > 0
