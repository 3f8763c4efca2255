"""Evaluation: batched rollouts on 2 cells write valid JSON and a PNG; the report page is written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
CELLS = "0.3,0.2,0.2;0.2,0.25,0.3"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    from eat_deploy.learning.synthetic import make_dataset
    from eat_deploy.learning.train import TrainConfig, train

    root = tmp_path_factory.mktemp("eval")
    data = make_dataset(root / "tiny.h5", trajectories=2, steps=50)
    for name, model in (("eat", "eat"), ("eabc", "eabc")):
        cfg = TrainConfig(model=model, horizon=3, d_model=16, n_layer=1, n_head=1, batch_size=8, steps=5, warmup=2,
                          hidden=[32], threads=1, export_onnx=False)
        train(cfg, data, root / "runs" / name, progress=False, log=lambda m: None)
    return root / "runs"


def test_eval_two_cells_json_and_png(runs, tmp_path):
    out = tmp_path / "ev"
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "eval", "--policy", str(runs / "eat"), "--policy",
                        str(runs / "eabc"), "--grid", CELLS, "--trials", "2", "--agents", "2", "--seconds", "0.6",
                        "--threads", "1", "--json", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert set(res["policies"]) == {"eat", "eabc"}
    for p in res["policies"].values():
        assert {"mean", "std", "cells", "cells_above_10", "fall_rate", "distance_m", "best_cells"} <= set(p)
        assert [c["shape"] for c in p["cells"]] == [[0.3, 0.2, 0.2], [0.2, 0.25, 0.3]]
        for c in p["cells"]:
            assert {"mean", "std", "distance_m", "fall_rate"} <= set(c)
    assert sum(p["best_cells"] for p in res["policies"].values()) == 2
    assert len(res["best"]) == 2
    assert json.loads((out / "eval.json").read_text())["grid"] == CELLS
    assert (out / "heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_writes_results_page(runs, tmp_path):
    from eat_deploy.learning.report import report

    out = tmp_path / "docs" / "results.md"
    res = report(runs, out, grid="0.3,0.2,0.2", trials=1, agents=1, seconds=0.4, nthread=1, log=lambda m: None)
    assert {"eat", "eabc"} <= set(res["methods"])
    text = out.read_text()
    assert "| EAT (`eat`) |" in text and "eat-deploy train --model eat" in text
    # the other-mode rows evaluate the same weights with e presented the other way
    assert res["results"]["clean"]["eat-raw-e"]["policy"]["embodiment_input"] == "raw"
    assert res["results"]["clean"]["eat"]["policy"]["embodiment_input"] == "clamp"
    assert "--embodiment-input raw" in text
    assert (out.parent / "figures" / "results_clean.png").is_file()
    # cached evaluations are reused
    res2 = report(runs, out, grid="0.3,0.2,0.2", trials=1, agents=1, seconds=0.4, nthread=1, log=lambda m: None)
    assert res2["results"]["clean"]["eat"] == res["results"]["clean"]["eat"]


def test_report_json_is_one_object_on_stdout(runs, tmp_path):
    """`report --json`: where the page and figures went, the methods and the wall-clock, alone on stdout."""
    from typer.testing import CliRunner

    from eat_deploy.cli import app

    out = tmp_path / "docs" / "results.md"
    args = ["report", "--runs", str(runs), "--out", str(out), "--grid", "0.3,0.2,0.2", "--trials", "1",
            "--agents", "1", "--seconds", "0.4", "--threads", "1"]
    r = CliRunner().invoke(app, [*args, "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["out"] == str(out) and res["figures"] == str(out.parent / "figures")
    assert {"eat", "eabc"} <= set(res["methods"]) and res["wall_s"] >= 0
    assert out.is_file() and (out.parent / "figures" / "results_clean.png").is_file()
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0 and r.stdout.startswith(f"wrote {out} (") and len(r.stdout.splitlines()) == 1


def test_eval_embodiment_input_override_and_bad_value(runs):
    from eat_deploy.errors import UserError
    from eat_deploy.learning.evaluate import evaluate

    kw = dict(trials=1, agents=1, seconds=0.2, nthread=1)
    res = evaluate([str(runs / "eabc")], "0.3,0.15,0.2", embodiment_input="raw", **kw)
    assert next(iter(res["policies"].values()))["embodiment_input"] == "raw"
    with pytest.raises(UserError, match="embodiment-input"):
        evaluate([str(runs / "eabc")], "0.3,0.15,0.2", embodiment_input="nearest", **kw)


def test_sigterm_of_eval_says_how_to_start_it_again(runs, tmp_path):
    """A real ``eval`` stopped by SIGTERM after its first policy: exit 130, one line saying it keeps nothing and
    the command that starts it again; nothing written to --out."""
    import signal

    from interrupting import interrupt_when

    out = tmp_path / "ev"
    args = ["eval", "--policy", str(runs / "eat"), "--policy", str(runs / "eabc"), "--grid", CELLS, "--trials", "2",
            "--agents", "2", "--seconds", "20", "--threads", "1", "--out", str(out)]
    rc, stdout, stderr = interrupt_when(args, lambda err: "cells > 10" in err, signal.SIGTERM)  # one policy done
    assert rc == 130 and stdout == "", stderr
    assert stderr.strip().splitlines()[-1] == (
        "interrupted: eval keeps no partial results; start it again with eat-deploy eval --policy "
        f"{runs / 'eat'} --policy {runs / 'eabc'} --grid '{CELLS}' --trials 2 --agents 2 --seconds 20 --threads 1 "
        f"--out {out}"), stderr
    assert "Traceback" not in stderr and not (out / "eval.json").exists()
