"""One evolution session on disk: the journal, the optimiser, suggestions, results, undo, resume.

No terminal here: :mod:`eat_deploy.evolve.wizard` drives it.  The session directory holds

* ``journal.jsonl``: the append-only source of truth (:mod:`.journal`);
* ``optimizer.pkl``: the pickled scikit-optimize ``Optimizer`` after the last result or undo,
  with the number of journal events it reflects, for bit-exact continuation;
* ``convergence.png``, ``report.md``: written by :mod:`.report`.

Determinism: every result is told to an optimiser on which exactly one ``ask`` was made since
the previous result or undo, and an undo rebuilds the optimiser from the remaining trials
(skopt cannot remove points).  Replaying the journal with these rules reproduces the pickled
state exactly, so a stale or missing pickle (a crash between the journal append and the pickle
write) is rebuilt to the same state and the next suggestion is the one the crashed run would
have made.  A build without a result (a crash or quit mid-trial) is *pending*: resuming returns
to it, so no trial is lost and none is run twice into the optimiser.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.parts import CatalogueError, load_catalogue, parse_catalogue
from eat_deploy.errors import UserError
from eat_deploy.evolve.journal import JOURNAL_NAME, Journal, atomic_write, read_events
from eat_deploy.evolve.optimizer import DEFAULT_INITIAL_POINTS, Build, SearchSpace, make_optimizer, to_point
from eat_deploy.evolve.trial import CAP_M, TrialSpec

OPTIMIZER_NAME = "optimizer.pkl"
LOCK_NAME = "lock"
DEFAULT_ITERATIONS = 20
MODES = ("hardware", "twin")
#: what a failed trial is told to the optimiser: no distance past the edge
FAILED_VALUE_M = 0.0
#: session settings that must match on resume
_FIXED = ("mode", "controller", "seed", "n_initial_points", "trial", "cap_m")


@dataclass
class SessionConfig:
    mode: str = "hardware"
    controller: str | None = None
    seed: int = 0
    iterations: int = DEFAULT_ITERATIONS
    n_initial_points: int = DEFAULT_INITIAL_POINTS
    cap_m: float = CAP_M
    trial: dict = field(default_factory=dict)  # TrialSpec fields (twin) or step description (hardware)
    catalogue: dict | None = None  # the raw catalogue, frozen into the session
    #: end the session when a trial reaches the cap; None: yes on hardware, no in the twin (full budget)
    stop_at_cap: bool | None = None

    def __post_init__(self) -> None:
        if self.stop_at_cap is None:
            self.stop_at_cap = self.mode == "hardware"
        if self.mode not in MODES:
            raise UserError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not 1 <= int(self.iterations) <= 1000:
            raise UserError(f"--iterations must be in 1..1000, got {self.iterations}")
        if not 1 <= int(self.n_initial_points) <= 100:
            raise UserError(f"initial points must be in 1..100, got {self.n_initial_points}")

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("mode", "controller", "seed", "iterations", "n_initial_points",
                                                "cap_m", "stop_at_cap", "trial", "catalogue")}


@dataclass
class Trial:
    """A built configuration and (once known) its result."""

    index: int
    build: Build
    suggested_x: tuple[int, int, int]
    status: str = "pending"  # pending, done, failed, undone
    result_m: float | None = None
    walked_through: bool = False
    reason: str | None = None
    extra: dict = field(default_factory=dict)
    time: str | None = None

    @property
    def active(self) -> bool:
        return self.status in ("done", "failed")

    @property
    def value_m(self) -> float:
        """What the optimiser is told (as distance): the result, or 0 for a failed trial."""
        return FAILED_VALUE_M if self.status == "failed" or self.result_m is None else float(self.result_m)

    def to_dict(self) -> dict:
        d = {
            "index": self.index,
            "embodiment": self.build.embodiment.to_list(),
            "parts": self.build.parts(),
            "result_m": self.result_m,
            "status": self.status,
            "walked_through": self.walked_through,
            "reason": self.reason,
            "x": list(self.build.x),
            "suggested_x": list(self.suggested_x),
            "time": self.time,
        }
        d.update({k: v for k, v in self.extra.items() if k not in d})
        return d


class Session:
    """Open (or create) a session directory; all changes go through the journal first."""

    def __init__(self, directory: Path, config: SessionConfig | None = None, iterations: int | None = None,
                 catalogue_path: Path | None = None, readonly: bool = False, expect: dict | None = None,
                 stop_at_cap: bool | None = None, lock: bool = False) -> None:
        """``config`` creates a new session; on an existing one, ``expect`` (the options given
        explicitly) must match what the session was started with.  ``lock``: hold the session's
        lock (one writing process at a time; the CLI does)."""
        self.dir = Path(directory)
        self.readonly = readonly
        jpath = self.dir / JOURNAL_NAME
        events = read_events(jpath)
        if not events:
            if readonly or config is None:
                raise UserError(f"no evolution session in {self.dir} (no {JOURNAL_NAME})")
            raw = config.catalogue if config.catalogue is not None else _raw_catalogue(catalogue_path)
            config.catalogue = raw
            self.config = config
            self.catalogue = parse_catalogue(raw, source=str(catalogue_path or "parts_catalogue.json"))
            self.space = SearchSpace(self.catalogue)
            self.dir.mkdir(parents=True, exist_ok=True)
            if lock:
                self._lock()
            self.journal = Journal(jpath)
            self.journal.append("session", version=1, config=config.to_dict(), n_points=self.space.n_points,
                                sizes=list(self.space.sizes))
        else:
            if events[0].get("event") != "session":
                raise UserError(f"{jpath}: the first event is not a session header")
            stored = SessionConfig(**{k: v for k, v in events[0]["config"].items()
                                      if k in SessionConfig.__dataclass_fields__})
            expect = dict(expect or {})
            if config is not None:
                expect.update({k: getattr(config, k) for k in _FIXED})

            trial_defaults = {**TrialSpec().to_dict(), **stored.trial}

            def stored_value(key: str):
                return trial_defaults.get(key[6:]) if key.startswith("trial.") else getattr(stored, key, None)

            diff = [k for k in expect if (k in _FIXED or k.startswith("trial.")) and expect[k] != stored_value(k)]
            if diff:
                shown = ", ".join(f"{k} (session: {json.dumps(stored_value(k))}, now: {json.dumps(expect[k])})"
                                  for k in diff)
                raise UserError(f"{self.dir} was started with other settings: {shown}; "
                                "resume with the same options (or none) or use a new --session")
            if catalogue_path is not None and _raw_catalogue(catalogue_path) != stored.catalogue:
                raise UserError(f"{self.dir} was started with another parts catalogue than {catalogue_path}; the "
                                "session keeps its own copy: resume without --catalogue or use a new --session")
            self.config = stored
            self.catalogue = parse_catalogue(stored.catalogue, source="session catalogue")
            self.space = SearchSpace(self.catalogue)
            if lock and not readonly:
                self._lock()
            self.journal = Journal(jpath) if not readonly else None
        if iterations is not None:
            self.config.iterations = int(iterations)
        if stop_at_cap is not None:
            self.config.stop_at_cap = bool(stop_at_cap)
        self._events = self.journal.events if self.journal is not None else events
        self._replay()
        self._opt = None  # committed optimiser state (before the next ask)
        self._asked = None  # (optimiser after one ask, the asked point)

    def _lock(self) -> None:
        """One writer per session: an flock on ``DIR/lock`` (released by the OS if the process dies)."""
        import fcntl

        self._lock_file = open(self.dir / LOCK_NAME, "a")  # noqa: SIM115 - held for the session's lifetime
        try:
            fcntl.flock(self._lock_file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock_file.close()
            raise UserError(f"{self.dir} is in use by another eat-deploy evolve process") from None

    # --- state from the journal ------------------------------------------------------------
    def _replay(self) -> None:
        self.trials: list[Trial] = []
        self.pending: Trial | None = None
        self.skipped: list[dict] = []
        self._skipped_since: set[tuple[int, int, int]] = set()
        self.finished_event: dict | None = None
        for ev in self._events[1:]:
            self._apply(ev)

    def _apply(self, ev: dict) -> None:
        kind = ev["event"]
        if kind == "build":
            self.pending = Trial(
                index=int(ev["index"]),
                build=self.space.as_built(ev["x"], spacer_ids=ev["parts"]["spacers"],
                                          front_measured_m=ev["parts"]["front_tube_measured_m"],
                                          hind_measured_m=ev["parts"]["hind_tube_measured_m"]),
                suggested_x=tuple(ev.get("suggested_x", ev["x"])),
                time=ev.get("time"),
            )
        elif kind == "result":
            t = self.pending
            if t is None or t.index != int(ev["index"]):
                raise UserError(f"journal: result for trial {ev['index']} without its build")
            t.status = ev["status"]
            t.result_m = ev.get("result_m")
            t.walked_through = bool(ev.get("walked_through", False))
            t.reason = ev.get("reason")
            t.extra = dict(ev.get("extra") or {})
            t.time = ev.get("time")
            self.trials.append(t)
            self.pending = None
            self._skipped_since = set()
        elif kind == "discard":
            if self.pending is not None:  # a discarded build counts as skipped: the next suggestion avoids it
                b = self.pending.build
                self.skipped.append({"x": list(b.x), "embodiment": b.embodiment.to_list(), "reason": ev.get("reason")})
                self._skipped_since.add(b.x)
            self.pending = None
        elif kind == "undo":
            for t in self.trials:
                if t.index == int(ev["index"]):
                    t.status = "undone"
            self._skipped_since = set()
        elif kind == "skip":
            self.skipped.append(ev)
            self._skipped_since.add(tuple(ev["x"]))
        elif kind == "finish":
            self.finished_event = ev

    def _append(self, kind: str, **fields) -> dict:
        if self.readonly:
            raise UserError("the session is open read-only")
        ev = self.journal.append(kind, **fields)
        self._apply(ev)
        return ev

    # --- queries -------------------------------------------------------------------------------
    @property
    def active(self) -> list[Trial]:
        return [t for t in self.trials if t.active]

    @property
    def next_index(self) -> int:
        return len(self.trials) + 1

    def best(self) -> Trial | None:
        done = [t for t in self.trials if t.status == "done" and t.result_m is not None]
        return max(done, key=lambda t: (t.result_m, -t.index)) if done else None

    def stop_reason(self) -> str | None:
        """``cap`` (a trial walked through, when the session stops there), ``budget`` (iterations done), else None."""
        if self.config.stop_at_cap and self.reached_cap():
            return "cap"
        if len(self.active) >= self.config.iterations:
            return "budget"
        return None

    def trials_to_cap(self) -> int | None:
        """How many done/failed trials it took to reach the cap (None: not reached)."""
        for n, t in enumerate(self.active, start=1):
            if t.status == "done" and t.result_m is not None and t.result_m >= self.config.cap_m - 1e-9:
                return n
        return None

    def reached_cap(self) -> bool:
        b = self.best()
        return b is not None and b.result_m is not None and b.result_m >= self.config.cap_m - 1e-9

    @property
    def finished(self) -> bool:
        return self.pending is None and self.stop_reason() is not None

    def status(self) -> dict:
        b = self.best()
        return {
            "session": str(self.dir),
            "mode": self.config.mode,
            "controller": self.config.controller,
            "seed": self.config.seed,
            "iterations": self.config.iterations,
            "trials": [t.to_dict() for t in self.trials],
            "best": None if b is None else {k: v for k, v in b.to_dict().items()
                                            if k in ("index", "embodiment", "parts", "result_m", "walked_through")},
            "pending": None if self.pending is None else self.pending.to_dict(),
            "skipped": [{"x": s["x"], "embodiment": s.get("embodiment"), "reason": s.get("reason")}
                        for s in self.skipped],
            "stop_reason": self.stop_reason(),
            "finished": self.finished,
            "stop_at_cap": self.config.stop_at_cap,
            "trials_to_cap": self.trials_to_cap(),
        }

    # --- optimiser --------------------------------------------------------------------------------
    def _opt_events(self) -> int:
        return sum(1 for e in self._events if e["event"] in ("result", "undo"))

    def _save_opt(self) -> None:
        atomic_write(self.dir / OPTIMIZER_NAME, pickle.dumps({"opt_events": self._opt_events(), "opt": self._opt}))

    def _fresh(self):
        return make_optimizer(self.space, self.config.seed, self.config.n_initial_points)

    def _rebuild(self, trials: list[Trial]):
        opt = self._fresh()
        act = [t for t in trials if t.active]
        if act:
            opt.tell([list(t.build.x) for t in act], [-t.value_m for t in act])
        return opt

    def _load_opt(self):
        """The committed optimiser: the pickle when it matches the journal, else a deterministic replay."""
        if self._opt is not None:
            return self._opt
        n = self._opt_events()
        start, opt = 0, None
        path = self.dir / OPTIMIZER_NAME
        if path.exists():
            try:
                blob = pickle.loads(path.read_bytes())
                if int(blob["opt_events"]) <= n:
                    start, opt = int(blob["opt_events"]), blob["opt"]
            except Exception:  # a damaged pickle is only a cache: replay the journal
                start, opt = 0, None
        # replay the optimiser-changing events after `start` (ask-then-tell per result; rebuild per undo)
        k = 0
        trials_so_far: dict[int, Trial] = {}
        by_index = {t.index: t for t in self.trials}
        for ev in self._events:
            if ev["event"] not in ("result", "undo"):
                continue
            k += 1
            idx = int(ev["index"])
            if ev["event"] == "result":
                trials_so_far[idx] = by_index[idx]
            if k <= start:
                continue
            if opt is None:
                opt = self._fresh() if k == 1 else self._rebuild(self._trials_at(k - 1))
            if ev["event"] == "result":
                t = by_index[idx]
                opt.ask()
                value = FAILED_VALUE_M if ev["status"] == "failed" or ev.get("result_m") is None else ev["result_m"]
                opt.tell(list(t.build.x), -float(value))
            else:
                opt = self._rebuild(self._trials_at(k))
        if opt is None:
            opt = self._fresh() if n == 0 else self._rebuild(self._trials_at(n))
        expected = [list(t.build.x) for t in self._trials_at(n) if t.active]
        if [list(map(int, x)) for x in opt.Xi] != expected:  # cache inconsistent with the journal
            opt = self._rebuild(self._trials_at(n))
        self._opt = opt
        if not self.readonly and (start != n or not path.exists()):
            self._save_opt()
        return opt

    def _trials_at(self, k: int) -> list[Trial]:
        """Trials with their status as of the k-th optimiser event (result/undo)."""
        seen: dict[int, str] = {}
        order: list[int] = []
        j = 0
        for ev in self._events:
            if ev["event"] not in ("result", "undo"):
                continue
            j += 1
            if j > k:
                break
            idx = int(ev["index"])
            if ev["event"] == "result":
                seen[idx] = ev["status"]
                order.append(idx)
            else:
                seen[idx] = "undone"
        by_index = {t.index: t for t in self.trials}
        out = []
        for idx in order:
            t = by_index[idx]
            out.append(Trial(t.index, t.build, t.suggested_x, seen[idx], t.result_m, t.walked_through, t.reason))
        return out

    # --- operations -----------------------------------------------------------------------------------
    def suggest(self) -> tuple[Build, tuple[int, int, int], bool]:
        """(build, suggested point, resumed): the pending build, or the optimiser's next suggestion.

        A suggestion already tried (or skipped since the last result) is replaced by a random
        untried buildable point (seeded, so a resume proposes the same).
        """
        if self.pending is not None:
            return self.pending.build, self.pending.suggested_x, True
        if self._asked is None:
            import copy
            import warnings

            opt = copy.deepcopy(self._load_opt())
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # skopt warns when it falls back to a random point
                x = to_point(opt.ask())
            self._asked = (opt, x)
        x = self._asked[1]
        tried = {t.build.x for t in self.active} | self._skipped_since
        if x in tried:
            free = sorted(self.space.feasible.points - tried)
            if not free:
                raise UserError("every buildable configuration has been tried or skipped")
            rng = np.random.default_rng([int(self.config.seed), len(self.active), len(self._skipped_since), 7])
            x = free[int(rng.integers(len(free)))]
        return self.space.build(x), x, False

    def record_build(self, build: Build, suggested_x) -> Trial:
        if self.pending is not None:
            raise UserError(f"trial {self.pending.index} is still open: give its result or discard it")
        self._append("build", index=self.next_index, x=list(build.x), suggested_x=[int(v) for v in suggested_x],
                     embodiment=build.embodiment.to_list(), parts=build.parts())
        return self.pending  # type: ignore[return-value]

    def record_result(self, status: str, result_m: float | None = None, walked_through: bool = False,
                      reason: str | None = None, extra: dict | None = None) -> Trial:
        t = self.pending
        if t is None:
            raise UserError("no trial is open")
        if status not in ("done", "failed"):
            raise UserError(f"status must be done or failed, got {status!r}")
        if status == "done":
            if result_m is None or not 0.0 <= float(result_m) <= self.config.cap_m + 1e-9:
                raise UserError(f"result must be a distance in [0, {self.config.cap_m:g}] m, got {result_m!r}")
            result_m = round(float(result_m), 4)
        else:
            result_m = None
            if not reason:
                raise UserError("a failed trial needs a reason")
        opt, _ = self._asked if self._asked is not None else (None, None)
        if opt is None:  # e.g. a pending trial after resume: one ask on the committed state
            import copy

            opt = copy.deepcopy(self._load_opt())
            opt.ask()
        self._append("result", index=t.index, status=status, result_m=result_m, walked_through=bool(walked_through),
                     reason=reason, extra=extra or {})
        value = FAILED_VALUE_M if status == "failed" else result_m
        opt.tell(list(t.build.x), -float(value))
        self._opt, self._asked = opt, None
        self._save_opt()
        return t

    def undo(self) -> Trial:
        """Void the last done/failed trial; the optimiser is rebuilt without it."""
        if self.pending is not None:
            raise UserError(f"trial {self.pending.index} is open: give its result or discard it before undo")
        act = self.active
        if not act:
            raise UserError("nothing to undo")
        t = act[-1]
        self._append("undo", index=t.index)
        self._opt, self._asked = self._rebuild(self.trials), None
        self._save_opt()
        return t

    def skip(self, build: Build, reason: str = "skipped by the operator") -> None:
        """Set a suggestion aside without a trial; the next suggestion avoids it."""
        self._append("skip", x=list(build.x), embodiment=build.embodiment.to_list(), parts=build.parts(),
                     reason=reason)

    def discard(self, reason: str = "discarded by the operator") -> None:
        """Give up the open build (no result); its index is reused by the next build."""
        if self.pending is None:
            raise UserError("no trial is open")
        self._append("discard", index=self.pending.index, reason=reason)

    def note_rerun(self, reason: str = "re-run") -> None:
        if self.pending is not None:
            self._append("rerun", index=self.pending.index, reason=reason)

    @property
    def last_event(self) -> str:
        return self._events[-1]["event"] if self._events else ""

    def finish(self) -> None:
        b = self.best()
        self._append("finish", reason=self.stop_reason(), best=None if b is None else b.to_dict())


def _raw_catalogue(path: Path | None) -> dict:
    from eat_deploy.paths import check_text

    cat_path = Path(path) if path is not None else None
    check_text(cat_path, "parts catalogue")  # a non-UTF-8 file is named, not a decoder's message
    load_catalogue(cat_path)  # validates, with file-specific messages
    from calibration.parts import DEFAULT_CATALOGUE

    try:
        return json.loads((cat_path or DEFAULT_CATALOGUE).read_text())
    except (OSError, json.JSONDecodeError) as exc:  # pragma: no cover - load_catalogue checked it
        raise CatalogueError(str(exc)) from None

