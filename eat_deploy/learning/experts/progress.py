"""Where a training campaign stands (``eat-deploy experts status``): done, running, left, and when it ends.

Read-only: it reads what the grid writes (``status.json`` in the runs folder, rewritten at every change) and each
running job's ``train.log`` (a line ``it N steps S ... R steps/s`` every few PPO iterations), so it can be asked
any time, from another terminal, while the campaign trains, after it stopped, or in a later session.

The ETA is the remaining experts times the mean wall-clock of the finished ones, divided by the workers, plus
what the running ones still need by the same mean; before the first child finishes there is no basis for one
(None).  The root race (from scratch or from an initial policy) is not a fair sample of a child, so the mean
leaves it out once a child has finished.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

_IT = re.compile(r"^it (\d+) steps (\d+) .* ([\d.]+) steps/s$")


def read_status(run_dir: Path) -> dict:
    """The grid's ``status.json`` of ``run_dir`` (a ``FileNotFoundError`` when no campaign wrote one)."""
    path = Path(run_dir) / "status.json"
    return json.loads(path.read_text())


def job_progress(run_dir: Path, name: str) -> dict:
    """A running job's last logged iteration: steps, steps/s, and how old that line is [s]."""
    log = Path(run_dir) / name / "train.log"
    out = {"name": name, "steps": None, "steps_per_s": None, "log_age_s": None}
    if not log.is_file():
        return out
    for line in reversed(log.read_text(errors="replace").splitlines()):
        m = _IT.match(line.strip())
        if m:
            out.update(steps=int(m.group(2)), steps_per_s=float(m.group(3)))
            break
    out["log_age_s"] = round(time.time() - log.stat().st_mtime, 1)
    return out


def campaign(run_dir: Path, workers: int = 2, now: float | None = None) -> dict:
    """Done, running and left, with an ETA [s] (module docstring); ``workers``: the campaign's parallel jobs."""
    st = read_status(run_dir)
    finished = st.get("experts", [])
    walls = [r["wall_s"] for r in finished if r.get("parent")] or [r["wall_s"] for r in finished]
    per_expert = sum(walls) / len(walls) if walls else None
    running = [job_progress(run_dir, n) for n in st.get("running", [])]
    left = max(st["total"] - len(finished) - len({n.split("_seed")[0] for n in st.get("running", [])}), 0)
    eta = None
    if per_expert is not None and any(r.get("parent") for r in finished):
        eta = round((left * per_expert) / max(workers, 1) + per_expert / 2, 0)
    updated = st.get("updated")
    return {
        "run_dir": str(run_dir), "updated": updated, "note": st.get("note", ""),
        "total": st["total"], "finished": len(finished), "passed": st.get("passed", 0),
        "failed": [r["name"] for r in finished if not r["pass"]],
        "running": running, "left": left, "wall_s": st.get("wall_s"),
        "mean_expert_wall_s": round(per_expert, 1) if per_expert is not None else None,
        "eta_s": eta, "done": [{k: r.get(k) for k in ("name", "pass", "steps", "wall_s")} for r in finished],
    }


__all__ = ["campaign", "job_progress", "read_status"]
