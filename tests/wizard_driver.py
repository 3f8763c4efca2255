"""The evolution wizard's real CLI with extra arguments for the ``eat-deploy run`` command it builds.

``wizard_argv(run_args, evolve_args)`` is a command line that runs ``eat-deploy evolve EVOLVE_ARGS``
unchanged except that every ``run`` it launches also gets ``RUN_ARGS`` (e.g. ``--no-guard --yes`` and
the test's LCM URL: a twin, no guard, no operator pressing Enter).
"""

from __future__ import annotations

import sys

DRIVER = ("import sys\n"
          "from eat_deploy.evolve import trial\n"
          "cut = sys.argv.index('--')\n"
          "extra, sys.argv = sys.argv[1:cut], ['eat-deploy', *sys.argv[cut + 1:]]\n"
          "built = trial.hardware_run_command\n"
          "trial.hardware_run_command = lambda *a, **k: built(*a, **k) + extra\n"
          "from eat_deploy.cli import main\n"
          "main()\n")


def wizard_argv(run_args: list[str], evolve_args: list[str]) -> list[str]:
    return [sys.executable, "-c", DRIVER, *run_args, "--", "evolve", *evolve_args]
