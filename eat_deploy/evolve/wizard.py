"""The operator wizard: a thin terminal layer over :class:`~eat_deploy.evolve.session.Session`.

Per generation: the build sheet, the operator's confirmation (optionally with measured lengths
or the parts actually fitted), the trial (twin: simulated here; hardware: optionally starting
``eat-deploy run``, then the operator types the result), then the table, the best so far and
the convergence plot.  ``auto`` (twin only) takes every suggestion without asking.

Ctrl-C (or SIGTERM) while ``eat-deploy run`` runs reaches ``run``, which soft-stops and exits 130
(:func:`eat_deploy.evolve.trial.launch_hardware_run`); the wizard then notes the interruption in the
journal (the build stays open: a resume returns to it) and exits 130.  Ctrl-C anywhere else prints the
same resume hint as ``q`` and exits 130.  Everything else is already in the journal, written before
each step.

A launched ``run`` that did not start the trial (its policy never stepped: refused, exit 3, or a usage
error) is not a trial: the wizard says why and offers retry or skip; nothing reaches the optimiser.
Each attempt keeps its own log (``trials/NNN/run-K.lcm``); the result records which one is the trial's.
Keys typed while a trial runs are discarded before the next prompt (a stray ``y`` answers nothing).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.table import Table

from calibration.parts import CatalogueError
from eat_deploy.evolve import inputs, report
from eat_deploy.evolve.optimizer import Build
from eat_deploy.evolve.session import Session
from eat_deploy.evolve.trial import RunInterrupted, TrialOutcome, run_log_path, start_failure
from sim_twin.embodiment import EmbodimentBox, EmbodimentError

TwinRunner = Callable[[Build], TrialOutcome]


class Quit(Exception):
    """The operator quit; everything so far is in the journal."""


class Wizard:
    def __init__(self, session: Session, console: Console, *, twin_runner: TwinRunner | None = None,
                 auto: bool = False, ask: Callable[[str], str] | None = None,
                 hardware_launcher: Callable[[Session, Build, int], dict | None] | None = None,
                 quiet: bool = False, trial_extra: dict | None = None,
                 training_range: tuple[str, EmbodimentBox] | None = None) -> None:
        self.s = session
        self.training_range = training_range  # (policy, its training box): the build sheet notes a shape outside
        self.trial_extra = dict(trial_extra or {})  # recorded with every twin result (e.g. the policy's hash)
        self.quiet = quiet  # one line per trial, no tables (evolve compare)
        self.c = console
        self.twin_runner = twin_runner
        self.auto = auto
        self._ask = ask or (lambda prompt: console.input(prompt, markup=False))
        self.hardware_launcher = hardware_launcher

    # --- small helpers ------------------------------------------------------------------------
    def ask(self, prompt: str) -> str:
        flush_typeahead()
        try:
            return self._ask(prompt)
        except EOFError:
            raise Quit() from None

    def ask_valid(self, prompt: str, parse):
        while True:
            text = self.ask(prompt)
            try:
                return parse(text)
            except (inputs.InputError, CatalogueError, EmbodimentError) as exc:
                self.c.print(f"rejected: {exc}")

    def show_progress(self) -> None:
        st = self.s.status()
        if st["trials"] and not self.quiet:
            self.c.print(report.trials_table(st))
        if not self.quiet:
            self.c.print(report.best_line(st))
        if any(t["status"] in ("done", "failed") for t in st["trials"]):
            report.plot_convergence(st, self.s.dir / report.PLOT_NAME, self.s.config.cap_m)

    def build_sheet(self, b: Build, index: int) -> Table:
        e = b.embodiment
        t = Table(title=f"Trial {index}: build sheet")
        for col in ("where", "part", "length"):
            t.add_column(col)
        t.add_row("FR, FL tibia", b.front.id, f"{b.front_measured_m:.3f} m (nominal {b.front.nominal_m:.3f})")
        t.add_row("HR, HL tibia", b.hind.id, f"{b.hind_measured_m:.3f} m (nominal {b.hind.nominal_m:.3f})")
        t.add_row("torso spacer stack", b.torso.label, f"{b.torso.thickness_m * 100:.0f} cm -> torso {e.torso:.3f}")
        t.add_row("embodiment", "", ", ".join(f"{v:.3f}" for v in e.values()))
        return t

    def show_build(self, b: Build, index: int) -> None:
        """The build sheet, and a note when the shape is outside the policy's training range."""
        self.c.print(self.build_sheet(b, index))
        note = self.range_note(b)
        if note:
            self.c.print(note)

    def range_note(self, b: Build) -> str | None:
        if self.training_range is None:
            return None
        name, box = self.training_range
        out = box.outside(b.embodiment)
        if not out:
            return None
        what = "; ".join(f"{n} {v:.3f} not in [{lo:.3f}, {hi:.3f}]" for n, v, lo, hi in out)
        how = ""
        if self.s.config.mode == "hardware":
            how = (" The wizard starts eat-deploy run with --allow-extrapolation." if self.hardware_launcher else
                   " Start eat-deploy run with --allow-extrapolation for it.")
        return f"note: outside {name}'s training range ({what}): the policy extrapolates.{how}"

    def saved_hint(self) -> str:
        return f"everything so far is saved in {self.s.dir}; run the same command to resume"

    # --- the loop ---------------------------------------------------------------------------------
    def run(self) -> str:
        """Run until the stop rule; returns 'finished' or 'quit'."""
        s = self.s
        self.c.print(f"evolution session {s.dir} ({s.config.mode}, policy {s.config.controller or '-'}, "
                     f"budget {s.config.iterations} trials, seed {s.config.seed})")
        if s.trials:
            self.c.print(f"resuming: {len(s.trials)} trial(s) in the journal")
            if not s.finished:
                self.show_progress()
        try:
            while not s.finished:
                self.generation()
            return self.finish()
        except Quit:
            self.c.print(f"quit: {self.saved_hint()}")
            return "quit"
        except KeyboardInterrupt:  # Ctrl-C: the journal holds everything; the command exits 130
            self.c.print(f"\ninterrupted: {self.saved_hint()}")
            raise

    def finish(self) -> str:
        s = self.s
        if s.last_event != "finish":
            s.finish()
        st = s.status()
        report.plot_convergence(st, s.dir / report.PLOT_NAME, s.config.cap_m)
        path = report.write_report(st, s.dir)
        reason = {"cap": "a trial walked through (the cap)", "budget": "trial budget reached"}.get(st["stop_reason"])
        if not self.quiet:
            self.c.print(report.trials_table(st))
        cap = (f" The cap was first reached at trial {st['trials_to_cap']} of the budget."
               if st["trials_to_cap"] and st["stop_reason"] != "cap" else "")
        self.c.print(f"finished: {reason}. {report.best_line(st)}.{cap}")
        self.c.print(f"report: {path}")
        return "finished"

    def generation(self) -> None:
        s = self.s
        build, suggested, resumed = s.suggest()
        index = s.pending.index if resumed else s.next_index
        if resumed:
            self.c.print(f"trial {index} was built ({report.parts_label(build.parts())}) but has no result yet")
        else:
            if not self.quiet:
                self.show_build(build, index)
            if not self.auto:
                build = self.choose_build(build, index)
                if build is None:  # skipped or undone: the next generation asks the optimiser again
                    return
            s.record_build(build, suggested)
        self.trial(build, index, resumed)

    def choose_build(self, build: Build, index: int) -> Build | None:
        """The operator's answer to the build sheet: the build to run, or None (skipped, undone)."""
        s = self.s
        prompt = ("Run it in the twin? y run / e other parts / s skip / u undo / q quit > "
                  if s.config.mode == "twin" else
                  "Build it, then: y built / m measured / e other parts / s skip / u undo / q quit > ")
        while True:
            choice = self.ask_valid(prompt, self.parse_build_choice)
            if choice == "q":
                raise Quit()
            if choice == "u":
                t = s.undo()
                self.c.print(f"undone: trial {t.index} (the optimiser forgets it)")
                self.show_progress()
                return None
            if choice == "s":
                s.skip(build)
                self.c.print("skipped: asking the optimiser for another build")
                return None
            if choice == "m":
                return self.enter_measured(build)
            if choice == "e":
                other = self.enter_parts(build, index)
                if other is None:  # back to the suggestion
                    self.show_build(build, index)
                    continue
                return other
            return build

    def parse_build_choice(self, text: str) -> str:
        choice = inputs.parse_build_choice(text)
        if choice == "u" and not self.s.active:
            raise inputs.InputError("nothing to undo: no trial has a result yet")
        return choice

    def enter_measured(self, b: Build) -> Build:
        fm = self.ask_measured("front", b.front, b.front_measured_m)
        hm = self.ask_measured("hind", b.hind, b.hind_measured_m)
        return self.s.space.as_built(b.x, spacer_ids=list(b.torso.spacers), front_measured_m=fm, hind_measured_m=hm)

    def ask_measured(self, side: str, tube, default_m: float) -> float:
        """A measured tube length, with the limits ``calibrate morphology`` applies (calibration.parts)."""
        from calibration.parts import check_measured

        v = self.ask_valid(f"measured {side} tube {tube.id} [m] (Enter: {default_m:.3f}) > ",
                           lambda t: inputs.parse_measured(t, tube, default_m))
        warning = check_measured(tube, v, side)
        if warning:
            self.c.print(f"note: {warning}")
        return v

    def enter_parts(self, b: Build, index: int) -> Build | None:
        """Other parts than suggested: entered, shown, confirmed before the trial; None: back to the suggestion."""
        from calibration.parts import parse_spacers

        sp = self.s.space

        def parse(text: str):
            parts = text.replace(",", " ").split()
            if len(parts) < 2:
                raise inputs.InputError("type: FRONT_TUBE HIND_TUBE [SPACER+SPACER...|none], e.g. 'T22 T19 S40+S10'")
            spacers = parse_spacers(" ".join(parts[2:]))
            x = sp.index_of(parts[0], parts[1], spacers)
            return sp.as_built(x, spacer_ids=spacers)

        while True:
            nb = self.ask_valid("parts fitted: FRONT_TUBE HIND_TUBE SPACERS (e.g. T22 T19 S40+S10) > ", parse)
            self.show_build(nb, index)
            verb = "run it in the twin" if self.s.config.mode == "twin" else "start the trial"
            answer = self.ask_valid(f"these parts? y {verb} / e enter again / n back to the suggestion > ",
                                    lambda t: inputs.parse_choice(t, inputs.PARTS_CHOICES))
            if answer == "y":
                return nb
            if answer == "n":
                return None

    def trial(self, build: Build, index: int, resumed: bool) -> None:
        s = self.s
        if s.config.mode == "twin":
            if resumed:
                s.note_rerun("resumed: the interrupted twin trial runs again")
            self.c.print(f"trial {index}: twin running embodiment {build.embodiment} ...")
            out = self.twin_runner(build)
            extra = {"fell": out.fell, "seconds": out.seconds, "max_x_m": out.max_x_m, **self.trial_extra}
            if out.episodes:
                extra["episodes"] = out.episodes
            s.record_result(out.status, out.result_m, out.walked_through, out.reason, extra=extra)
            self.c.print(f"trial {index}: " + (f"{out.result_m:.2f} m past the edge"
                                               + (" (walked through)" if out.walked_through else "")
                                               + (", fell" if out.fell else "")
                                               if out.status == "done" else f"failed: {out.reason}"))
            self.show_progress()
            return
        # hardware: the operator runs the robot (optionally through eat-deploy run) and types the result
        attempts: list[dict] = []  # this trial's eat-deploy run attempts, each with its own log
        while True:
            run_info = self.launch(build, index) if self.hardware_launcher is not None else None
            if run_info is not None:
                attempts.append({k: run_info.get(k) for k in ("log", "exit_code", "policy_steps", "distance_m")})
                failure = start_failure(run_info)
                if failure is not None:
                    if self.after_failed_start(index, failure, run_info):
                        continue
                    return
                self.c.print(f"eat-deploy run: exit {run_info.get('exit_code')}, odometry distance "
                             f"{run_info.get('distance_m')} m, fell {run_info.get('fell')} (type the "
                             "distance past the edge you measured)")
            self.c.print(f"enter the result: {inputs.RESULT_HELP}")
            r = self.ask_valid(f"result of trial {index}: {inputs.RESULT_PROMPT}",
                               lambda t: inputs.parse_result(t, s.config.cap_m))
            if r.kind == "quit":
                raise Quit()
            if r.kind == "rerun":
                s.note_rerun("re-run" + (f" (the earlier attempt's log stays: {run_info['log']})"
                                         if run_info and run_info.get("log") else ""))
                self.c.print(f"re-running trial {index} with the same build")
                continue
            if r.kind == "skip":
                s.discard()
                self.c.print(f"discarded the build of trial {index}")
                return
            extra = {"run": run_info} if run_info else {}
            if len(attempts) > 1:
                extra["attempts"] = attempts
            s.record_result(r.kind, r.result_m, r.walked_through, r.reason, extra=extra)
            self.c.print(f"recorded trial {index}: " + report.fmt_result(s.trials[-1].to_dict())
                         + (f" (its log: {run_info['log']})" if run_info and run_info.get("log") else ""))
            self.show_progress()
            return

    def launch(self, build: Build, index: int) -> dict | None:
        """Offer to start ``eat-deploy run`` for this build; its info (summary, exit code, log) or None."""
        s = self.s
        self.c.print("before eat-deploy run: the SPI controller and `eat-deploy guard` run on the robot, "
                     "Cheetah's GUI or the gamepad on the laptop (docs/robot.md, section 9); run refuses "
                     "to start without the guard")
        if not self.ask_valid("start eat-deploy run for this build now? [y/n] > ", inputs.parse_yes_no):
            return None
        try:
            return self.hardware_launcher(s, build, index)
        except RunInterrupted as exc:  # run did its soft stop and exited; the build stays open
            s.note_rerun(f"eat-deploy run interrupted (Ctrl-C, exit {exc.exit_code}): trial {index} "
                         "has no result yet, it runs again on resume")
            self.c.print(f"eat-deploy run: interrupted, exit {exc.exit_code} after its soft stop")
            raise

    def after_failed_start(self, index: int, failure: str, run_info: dict) -> bool:
        """``run`` never drove the robot: not a trial.  Say why; True: retry, False: the build is discarded."""
        s = self.s
        code = run_info.get("exit_code")
        what = f"eat-deploy run did not start trial {index}: {failure} (exit {code})"
        self.c.print(f"{what}; this is not a trial, nothing is recorded")
        choice = self.ask_valid("r retry / s skip (discard this build) / q quit > ",
                                lambda t: inputs.parse_choice(t, inputs.RETRY_CHOICES))
        if choice == "q":
            raise Quit()
        if choice == "s":
            s.discard(what)
            self.c.print(f"discarded the build of trial {index}: asking the optimiser for another build")
            return False
        s.note_rerun(f"retry: {what}")
        self.c.print(f"retrying trial {index} with the same build")
        return True


def flush_typeahead(stream=None) -> None:
    """Discard what was typed before this prompt (keys pressed while a trial ran): a stray ``y`` must not
    answer a question the operator has not seen.  Only on a terminal this process reads in the foreground."""
    import termios

    stream = sys.stdin if stream is None else stream
    try:
        fd = stream.fileno()
        if os.isatty(fd) and os.tcgetpgrp(fd) == os.getpgrp():
            termios.tcflush(fd, termios.TCIFLUSH)
    except (AttributeError, OSError, ValueError, termios.error):  # not a terminal (a pipe, a test's stand-in)
        pass


def morphology_record(session: Session, build: Build, index: int) -> dict:
    return {"embodiment": build.embodiment.to_list(), "parts": build.parts(), "trial": index,
            "session": str(session.dir), "source": "eat-deploy evolve"}


def write_trial_files(session: Session, build: Build, index: int) -> tuple[Path, Path]:
    """(morphology record, this attempt's LCM log path) for a hardware trial under ``trials/NNN/``: every
    attempt its own log, ``run-1.lcm``, ``run-2.lcm``..."""
    import json

    d = session.dir / "trials" / f"{index:03d}"
    d.mkdir(parents=True, exist_ok=True)
    morph = d / "morphology.json"
    morph.write_text(json.dumps(morphology_record(session, build, index), indent=2) + "\n")
    log = run_log_path(d)
    log.touch()  # taken: a run that stops before writing its log leaves it empty, the next attempt gets the next
    return morph, log


__all__ = ["Quit", "Wizard", "flush_typeahead", "morphology_record", "write_trial_files"]
