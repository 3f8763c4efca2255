"""Every shape of a grid (``train_grid``): a root raced from scratch, then warm-started children.

Why this shape: a from-scratch expert costs ~2-3 M steps, a warm start from a good neighbour
~0.1-0.5 M (the paper's appendix), so one root expert (the stock shape) is trained from scratch,
raced over one seed per worker (the first to pass the gate stops the others), and every other
shape is warm-started from the nearest finished expert that passed the gate
(:func:`choose_parent`).  Jobs run in a local process pool (one single-threaded training per
worker) or as Ray tasks (1 CPU each).  ``manifest.json`` and ``status.json`` are rewritten after
every finished expert, and each job checkpoints as it goes, so ``resume`` continues an interrupted
grid: finished experts are kept and running ones continue from their checkpoints.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from eat_deploy.errors import UserError
from eat_deploy.learning.experts import gate as gates
from eat_deploy.learning.experts import registry
from eat_deploy.learning.experts.runner import train_one
from eat_deploy.learning.experts.settings import CHILD_SCREEN_EVERY, max_steps, ppo_settings
from eat_deploy.paths import EXPERTS_REGISTRY, EXPERTS_RUNS
from eat_deploy.resume import sigterm_interrupts


def _distance(a, b) -> float:
    """Shape distance in grid steps (torso step 0.1, tibia step 0.05)."""
    return abs(a[0] - b[0]) / 0.1 + abs(a[1] - b[1]) / 0.05 + abs(a[2] - b[2]) / 0.05


def choose_parent(shape, finished: list[dict], exclude: tuple = ()) -> dict | None:
    """Nearest finished expert that passed the gate; ties broken by gait quality."""
    finished = [r for r in finished if r.get("run_dir") not in exclude and r["shape"] != shape] or finished
    ok = [r for r in finished if r["pass"]] or finished
    if not ok:
        return None
    return min(ok, key=lambda r: (round(_distance(shape, r["shape"]), 6), -r["gate"]["score"]))


class LocalPool:
    """Jobs in spawned worker processes (one single-threaded training each); ``fn`` runs each job."""

    def __init__(self, workers: int, fn=train_one) -> None:
        import concurrent.futures as cf
        import multiprocessing as mp

        self.cf, self.fn = cf, fn
        self.ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))

    def submit(self, job):
        return self.ex.submit(self.fn, job)

    def wait(self, futures):
        done, _ = self.cf.wait(futures, return_when=self.cf.FIRST_COMPLETED)
        return [(f, f.result()) for f in done]

    def abort(self) -> None:
        """Stop the workers now (Ctrl-C, SIGTERM): each keeps its last checkpoint (written whole or not at all),
        ``--resume`` continues.  SIGKILL: a worker may have inherited SIGTERM ignored."""
        for proc in list(getattr(self.ex, "_processes", {}).values()):
            proc.kill()
        self.ex.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        self.ex.shutdown(wait=True)


class RayPool:
    """Jobs as Ray tasks (1 CPU each) on the cluster at ``address``."""

    def __init__(self, address: str) -> None:
        import ray

        self.ray = ray
        if not ray.is_initialized():
            ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
        self.remote = ray.remote(num_cpus=1)(train_one)

    def submit(self, job):
        return self.remote.remote(job)

    def wait(self, futures):
        done, _ = self.ray.wait(list(futures), num_returns=1)
        return [(f, self.ray.get(f)) for f in done]

    def abort(self) -> None:
        pass  # Ray cancels a driver's tasks when the driver exits

    def close(self) -> None:
        pass


def train_grid(shapes, out_dir: Path = EXPERTS_REGISTRY, run_dir: Path = EXPERTS_RUNS, workers: int = 2,
               resume: bool = False, ray_address: str | None = None, job_overrides: dict | None = None,
               grid_name: str = "custom", status_file: Path | None = None, progress=None,
               single_dir: Path | None = None, retry_failed: bool = False,
               refine: list | None = None, refine_steps: int = 300_000, refine_margin: float = 1.05,
               retry_shapes: list | None = None) -> dict:
    """Train every shape: root from scratch (raced over ``workers`` seeds), the rest warm-started.

    ``progress(status)`` is called with every status update; returns the manifest.  ``job_overrides["task"]``
    (default ``"v1"``) is the env task of every job; a registry holds experts of one task only.
    """
    from sim_twin.embodiment import PAPER_STOCK

    out_dir, run_dir = Path(out_dir), Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    manifest = registry.load_manifest(out_dir) if resume else registry.empty_manifest()
    task = (job_overrides or {}).get("task", "v1")
    if manifest["experts"] and manifest.get("task", "v1") != task:
        raise UserError(f"{out_dir} holds task {manifest.get('task', 'v1')} experts; this run trains task {task} "
                        "(use another --out)")
    manifest["task"] = task
    if not resume and any(run_dir.glob("*/ckpt.pt")):
        for p in run_dir.iterdir():
            if p.is_dir():
                shutil.rmtree(p)
    if not (resume and grid_name == "custom" and manifest.get("grid")):  # --shape keeps the registry's grid
        manifest["grid"] = grid_name
    manifest["obs_layout"] = registry.OBS_LAYOUTS[task]
    grid = _Grid(len(shapes), out_dir, run_dir, manifest, dict(job_overrides or {}),
                 Path(status_file or run_dir / "status.json"), progress, single_dir, PAPER_STOCK.to_list())
    grid.take_back([s.to_list() for s in shapes], retry_failed, retry_shapes or [], refine or [])
    todo = [s.to_list() for s in shapes if registry.shape_name(s.to_list()) not in grid.finished]
    todo += [r["shape"] for r in grid.refining.values() if r["shape"] not in todo]
    pool = RayPool(ray_address) if ray_address else LocalPool(workers)
    root = grid.stock if grid.stock in todo else (todo[0] if todo else None)
    try:
        with sigterm_interrupts():
            if root is not None and not grid.finished:
                grid.race_root(pool, root, max(1, workers if not ray_address else 2), resume)
                todo = [s for s in todo if s != root]
            grid.status("children")
            grid.children(pool, todo, max(workers, 1), resume, refine_steps, refine_margin)
            grid.status("done", state="done")
    except BaseException as exc:
        pool.abort()  # no orphaned worker keeps training after its grid stopped
        if isinstance(exc, KeyboardInterrupt):  # Ctrl-C, SIGTERM: nothing runs any more, --resume continues
            grid.running.clear()
            grid.status("interrupted", state="interrupted")
        raise
    pool.close()
    return manifest


def summary(manifest: dict, out_dir: Path, run_dir: Path, single_dir: Path | None, wall_s: float) -> dict:
    """What ``experts train --json`` prints: where the results went, the counts, the wall-clock."""
    experts = manifest["experts"]
    return {"registry": str(out_dir), "manifest": str(Path(out_dir) / "manifest.json"), "runs": str(run_dir),
            "status": str(Path(run_dir) / "status.json"), "single_out": str(single_dir) if single_dir else None,
            "grid": manifest.get("grid"), "task": manifest.get("task", "v1"), "experts": len(experts),
            "passed": sum(bool(r["pass"]) for r in experts),
            "failed": [r["name"] for r in experts if not r["pass"]],
            "total_steps": int(manifest.get("total_steps", 0)),
            "registry_wall_s": manifest.get("total_wall_s", 0.0), "wall_s": round(wall_s, 1)}


class _Grid:
    """The state of one ``train_grid`` call: finished and running experts, status and manifest writes."""

    def __init__(self, total: int, out_dir: Path, run_dir: Path, manifest: dict, overrides: dict,
                 status_file: Path, progress, single_dir: Path | None, stock: list) -> None:
        self.total, self.out_dir, self.run_dir, self.manifest = total, out_dir, run_dir, manifest
        self.overrides, self.status_file, self.progress, self.single_dir = overrides, status_file, progress, single_dir
        self.stock = stock
        self.task = overrides.get("task", "v1")
        self.caps = max_steps(self.task)  # (root, child) step caps unless the overrides name them
        self.base = {"run_dir": str(run_dir), "out_dir": str(out_dir), **overrides}
        self.finished = {r["name"]: r for r in manifest["experts"]}
        self.retry: dict = {}  # name -> the record of the try a new job may replace
        self.refining: dict = {}  # name -> the record of an expert continued from its own checkpoint
        self.running: dict = {}  # future -> job
        self.t0 = time.time() - manifest.get("total_wall_s", 0.0)

    def take_back(self, shapes: list, retry_failed: bool, retry_shapes: list, refine: list) -> None:
        """Move the experts to train again out of ``finished``: failed ones, ``--retry`` and ``--refine``."""
        if retry_failed:  # failed experts get one fresh try from another parent
            for r in list(self.finished.values()):
                if not r["pass"] and r["shape"] in shapes:
                    self.retry[r["name"]] = self.finished.pop(r["name"])
        for e in retry_shapes:  # a fresh try from another parent, even for an expert that passed
            name = registry.shape_name(e.to_list())
            if name in self.finished:
                self.retry[name] = self.finished.pop(name)
        for e in refine:  # continue an expert from its own checkpoint until it passes with a margin
            name = registry.shape_name(e.to_list())
            if name not in self.finished:
                raise UserError(f"--refine {e}: no finished expert {name} in {self.out_dir}")
            self.refining[name] = self.retry[name] = self.finished.pop(name)

    def status(self, note: str = "", state: str = "running") -> None:
        """Rewrite status.json atomically and tell ``progress``; ``state``: running, done or interrupted."""
        st = {"updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "state": state,
              "finished": len(self.finished),
              "passed": sum(r["pass"] for r in self.finished.values()), "total": self.total,
              "running": [j["name"] + j.get("suffix", "") for j in self.running.values()],
              "wall_s": round(time.time() - self.t0, 1), "note": note,
              "experts": [{k: r[k] for k in ("name", "pass", "steps", "wall_s", "parent")} for r in
                          self.finished.values()]}
        tmp = self.status_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(st, indent=2))
        tmp.replace(self.status_file)
        if self.progress is not None:
            self.progress(st)

    def record(self, res: dict) -> None:
        """A finished expert into the manifest (rewritten), and the stock one into ``single_dir``."""
        self.finished[res["name"]] = res
        m = self.manifest
        m["experts"] = sorted(self.finished.values(), key=lambda r: r["shape"])
        for r in m["experts"]:
            r["checkpoint"] = r["name"] + "/"
        m["total_wall_s"] = round(time.time() - self.t0, 1)
        m["total_steps"] = int(sum(r.get("steps_both_tries", r["steps"]) for r in self.finished.values()))
        registry.write_manifest(self.out_dir, m)
        if self.single_dir is not None and res["shape"] == self.stock and (self.out_dir / res["name"]).is_dir():
            registry.copy_expert(self.out_dir / res["name"], Path(self.single_dir))

    def race_root(self, pool, root: list, seeds: int, resume: bool) -> None:
        """The root from scratch, one seed per job; the first to pass stops the others; the best is kept."""
        stop = self.run_dir / "stop_root"
        stop.unlink(missing_ok=True)
        for s in range(seeds):
            job = {**self.base, "shape": root, "name": registry.shape_name(root), "suffix": f"_seed{s}", "seed": s,
                   "stop_file": str(stop), "resume": resume,
                   "max_steps": self.overrides.get("root_max_steps") or self.caps[0], "no_export": True}
            self.running[pool.submit(job)] = job
        self.status("root race")
        results = []
        while self.running:
            for f, res in pool.wait(list(self.running)):
                results.append(res)
                self.running.pop(f)
                if res["pass"]:
                    stop.touch()
                self.status("root race")
        stop.unlink(missing_ok=True)
        res = max(results, key=lambda r: (r["pass"], r["gate"]["score"]))
        self.export_root(res)
        res["wall_s"] = round(max(r["wall_s"] for r in results), 1)
        res["steps"] = int(sum(r["steps"] for r in results))
        res["note"] = f"root: best of {len(results)} seeds raced in parallel; steps summed over seeds"
        self.record(res)

    def export_root(self, res: dict) -> None:
        """Export the race winner under the shape's name, and gate the exported actor itself.

        The checkpoint's gate may be from an earlier best, so the exported actor is gated again.
        """
        from eat_deploy.control.policy_step import ObsSpec
        from eat_deploy.policy.expert import load_expert

        out = self.out_dir / res["name"]
        registry.export_checkpoint(Path(res["run_dir"]), out, res, ppo_settings(self.overrides.get("ppo")))
        pol = load_expert(out, json.loads((out / "config.json").read_text()))
        res["gate"] = gates.run_gate(self.task, [pol.act], [res["shape"]],
                                     self.overrides.get("gate_episodes", gates.GATE_EPISODES),
                                     self.overrides.get("gate_seconds", gates.GATE_SECONDS), 1234,
                                     obs_spec=ObsSpec.of(pol))[0]
        res["pass"] = res["gate"]["pass"]
        registry.record_gate(out, res["gate"])

    def child_job(self, shape: list, resume: bool, refine_steps: int, refine_margin: float) -> dict:
        """The job of one child: warm-started from the best parent (another one for a retry)."""
        name = registry.shape_name(shape)
        old = self.retry.get(name)
        par = choose_parent(shape, list(self.finished.values()), exclude=(old.get("parent"),) if old else ())
        job = {**self.base, "shape": shape, "name": name, "seed": 0, "resume": resume and not old,
               "suffix": "_retry" if old else "", "parent": par["run_dir"] if par else None,
               "max_steps": self.overrides.get("child_max_steps") or self.caps[1],
               "screen_every": self.overrides.get("child_screen_every", CHILD_SCREEN_EVERY)}
        if name in self.refining:
            r0 = self.refining[name]
            job.update(resume=True, suffix=Path(r0["run_dir"]).name[len(r0["name"]):], parent=r0.get("parent"),
                       gate_margin=refine_margin,
                       max_steps=registry.checkpoint_steps(Path(r0["run_dir"])) + refine_steps)
        if old:  # a retry exports beside the registry; it replaces the first try only if better
            job["out_dir"] = str(self.run_dir / "retry_exports")
        return job

    def children(self, pool, todo: list, workers: int, resume: bool, refine_steps: int,
                 refine_margin: float) -> None:
        """Every other shape, nearest to the finished ones first, ``workers`` at a time."""
        while todo or self.running:
            while todo and len(self.running) < workers:
                done = list(self.finished.values())
                todo.sort(key=lambda s: min((_distance(s, r["shape"]) for r in done), default=0))
                job = self.child_job(todo.pop(0), resume, refine_steps, refine_margin)
                self.running[pool.submit(job)] = job
                self.status("children")
            for f, res in pool.wait(list(self.running)):
                self.running.pop(f)
                if res["name"] in self.retry:
                    res = self.keep_better(res)
                self.record(res)
                self.status("children")

    def keep_better(self, res: dict) -> dict:
        """A retried or refined expert against its first try: the better one stays in the registry."""
        name = res["name"]
        old = self.retry[name]
        refined = name in self.refining
        res["previous_try"] = {k: old[k] for k in ("steps", "wall_s", "parent", "gate")}
        new_dir = self.run_dir / "retry_exports" / name
        if refined:  # the refined run continued the same run: count new steps
            res["steps"] = max(res["steps"] - int(old.get("run_steps", old["steps"])), 0) + old["steps"]
            res["refined"] = True
        if not res["pass"] and old["gate"]["score"] >= res["gate"]["score"]:
            res = {**old, "retried": {k: res[k] for k in ("steps", "wall_s", "parent", "gate")}}
            shutil.rmtree(new_dir, ignore_errors=True)
        else:
            shutil.rmtree(self.out_dir / name, ignore_errors=True)
            shutil.move(str(new_dir), str(self.out_dir / name))
        res["steps_both_tries"] = res["steps"] if refined else old["steps"] + (res.get("retried") or res)["steps"]
        return res
