"""The operator wizard: a thin terminal layer over :class:`~eat_deploy.evolve.session.Session`.

Per generation: the build sheet, the operator's confirmation (optionally with measured lengths
or the parts actually fitted), the trial (twin: simulated here; hardware: optionally starting
``eat-deploy run``, then the operator types the result), then the table, the best so far and
the convergence plot.  ``auto`` (twin only) takes every suggestion without asking.

Ctrl-C (or SIGTERM) while ``eat-deploy run`` runs reaches ``run``, which soft-stops and exits 130
(:func:`eat_deploy.evolve.trial.launch_hardware_run`); the wizard then notes the interruption in the
journal (the build stays open: a resume returns to it) and exits 130.  Everything else is already in
the journal, written before each step.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.table import Table

from calibration.parts import CatalogueError
from eat_deploy.evolve import inputs, report
from eat_deploy.evolve.optimizer import Build
from eat_deploy.evolve.session import Session
from eat_deploy.evolve.trial import RunInterrupted, TrialOutcome
from sim_twin.embodiment import EmbodimentError

TwinRunner = Callable[[Build], TrialOutcome]


class Quit(Exception):
    """The operator quit; everything so far is in the journal."""


class Wizard:
    def __init__(self, session: Session, console: Console, *, twin_runner: TwinRunner | None = None,
                 auto: bool = False, ask: Callable[[str], str] | None = None,
                 hardware_launcher: Callable[[Session, Build, int], dict | None] | None = None,
                 quiet: bool = False, trial_extra: dict | None = None) -> None:
        self.s = session
        self.trial_extra = dict(trial_extra or {})  # recorded with every twin result (e.g. the policy's hash)
        self.quiet = quiet  # one line per trial, no tables (evolve compare)
        self.c = console
        self.twin_runner = twin_runner
        self.auto = auto
        self._ask = ask or (lambda prompt: console.input(prompt, markup=False))
        self.hardware_launcher = hardware_launcher

    # --- small helpers ------------------------------------------------------------------------
    def ask(self, prompt: str) -> str:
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
        except Quit:
            self.c.print(f"quit: everything so far is saved in {s.dir}; run the same command to resume")
            return "quit"
        except KeyboardInterrupt:  # Ctrl-C: the journal holds everything; the command exits 130
            self.c.print(f"interrupted: everything so far is saved in {s.dir}; run the same command to resume")
            raise
        return self.finish()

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
                self.c.print(self.build_sheet(build, index))
            if not self.auto:
                prompt = ("Run it in the twin? y run / e other parts / s skip / u undo / q quit > "
                          if s.config.mode == "twin" else
                          "Build it, then: y built / m measured / e other parts / s skip / u undo / q quit > ")
                choice = self.ask_valid(prompt, inputs.parse_build_choice)
                if choice == "q":
                    raise Quit()
                if choice == "u":
                    t = s.undo()
                    self.c.print(f"undone: trial {t.index} (the optimiser forgets it)")
                    self.show_progress()
                    return
                if choice == "s":
                    s.skip(build)
                    self.c.print("skipped: asking the optimiser for another build")
                    return
                if choice == "m":
                    build = self.enter_measured(build)
                elif choice == "e":
                    build = self.enter_parts(build)
            s.record_build(build, suggested)
        self.trial(build, index, resumed)

    def enter_measured(self, b: Build) -> Build:
        fm = self.ask_valid(f"measured front tube {b.front.id} [m] (Enter: {b.front_measured_m:.3f}) > ",
                            lambda t: inputs.parse_measured(t, b.front.nominal_m, b.front_measured_m))
        hm = self.ask_valid(f"measured hind tube {b.hind.id} [m] (Enter: {b.hind_measured_m:.3f}) > ",
                            lambda t: inputs.parse_measured(t, b.hind.nominal_m, b.hind_measured_m))
        return self.s.space.as_built(b.x, spacer_ids=list(b.torso.spacers), front_measured_m=fm, hind_measured_m=hm)

    def enter_parts(self, b: Build) -> Build:
        sp = self.s.space

        def parse(text: str):
            parts = text.replace(",", " ").split()
            if len(parts) < 2:
                raise inputs.InputError("type: FRONT_TUBE HIND_TUBE [SPACER+SPACER...|none], e.g. 'T22 T19 S40+S10'")
            spacers = inputs.parse_spacers(" ".join(parts[2:]))
            x = sp.index_of(parts[0], parts[1], spacers)
            return sp.as_built(x, spacer_ids=spacers)

        nb = self.ask_valid("parts fitted: FRONT_TUBE HIND_TUBE SPACERS (e.g. T22 T19 S40+S10) > ", parse)
        self.c.print(self.build_sheet(nb, self.s.next_index))
        return nb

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
        while True:
            run_info = None
            if self.hardware_launcher is not None:
                self.c.print("before eat-deploy run: the SPI controller and `eat-deploy guard` run on the robot, "
                             "Cheetah's GUI or the gamepad on the laptop (docs/robot.md, section 9); run refuses "
                             "to start without the guard")
                if self.ask_valid("start eat-deploy run for this build now? [y/n] > ", inputs.parse_yes_no):
                    try:
                        run_info = self.hardware_launcher(s, build, index)
                    except RunInterrupted as exc:  # run did its soft stop and exited; the build stays open
                        s.note_rerun(f"eat-deploy run interrupted (Ctrl-C, exit {exc.exit_code}): trial {index} "
                                     "has no result yet, it runs again on resume")
                        self.c.print(f"eat-deploy run: interrupted, exit {exc.exit_code} after its soft stop")
                        raise
                    if run_info is not None:
                        self.c.print(f"eat-deploy run: exit {run_info.get('exit_code')}, odometry distance "
                                     f"{run_info.get('distance_m')} m, fell {run_info.get('fell')} (type the "
                                     "distance past the edge you measured)")
            self.c.print(f"enter the result: {inputs.RESULT_HELP}")
            r = self.ask_valid(f"result of trial {index} (m / w / f REASON / r / s / q) > ",
                               lambda t: inputs.parse_result(t, s.config.cap_m))
            if r.kind == "quit":
                raise Quit()
            if r.kind == "rerun":
                s.note_rerun()
                self.c.print(f"re-running trial {index} with the same build")
                continue
            if r.kind == "skip":
                s.discard()
                self.c.print(f"discarded the build of trial {index}")
                return
            extra = {"run": run_info} if run_info else {}
            s.record_result(r.kind, r.result_m, r.walked_through, r.reason, extra=extra)
            self.c.print(f"recorded trial {index}: " + report.fmt_result(s.trials[-1].to_dict()))
            self.show_progress()
            return


def morphology_record(session: Session, build: Build, index: int) -> dict:
    return {"embodiment": build.embodiment.to_list(), "parts": build.parts(), "trial": index,
            "session": str(session.dir), "source": "eat-deploy evolve"}


def write_trial_files(session: Session, build: Build, index: int) -> tuple[Path, Path]:
    """(morphology record, LCM log path) for a hardware trial under ``trials/NNN/``."""
    import json

    d = session.dir / "trials" / f"{index:03d}"
    d.mkdir(parents=True, exist_ok=True)
    morph = d / "morphology.json"
    morph.write_text(json.dumps(morphology_record(session, build, index), indent=2) + "\n")
    return morph, d / "run.lcm"


__all__ = ["Quit", "Wizard", "morphology_record", "write_trial_files"]
