"""Which policy and which body a command runs: ``--policy``, ``--embodiment`` / ``--morphology``.

One rule for every command (run, demo, bench loop, evolve, twin, calibrate, replay):

* the policy: the one named, else the first bundled of :data:`DEFAULT_POLICIES` (``stand`` where a
  command may only stand);
* the body: ``--embodiment T,F,H`` or ``--morphology FILE`` (never both), else
  :func:`default_embodiment` of the policy: the shape it was trained on, else the real robot's
  :data:`~sim_twin.embodiment.STOCK` if inside its limit (the measured envelope, else the training range,
  :func:`eat_deploy.control.safety.embodiment_limit`), else the paper's
  :data:`~sim_twin.embodiment.PAPER_STOCK`, else the centre of that box; without a policy, STOCK.
"""

from __future__ import annotations

from pathlib import Path

from eat_deploy.errors import UserError
from eat_deploy.paths import check_text
from sim_twin.embodiment import PAPER_STOCK, STOCK, Embodiment, EmbodimentError

#: bundled policies tried, in order, when --policy is not given
DEFAULT_POLICIES = ("eat", "ppo-single")
#: the policy that only stands up and holds the default pose
STAND = "stand"


def default_policy_name(allow_stand: bool = False, walking_only: bool = False) -> str:
    """The first bundled walking policy; ``stand`` if allowed, else a user error naming ``--policy``.

    ``walking_only``: the command has no use for ``stand`` (evolve), so the error does not offer it.
    """
    from eat_deploy.policy.base import bundled_names

    bundled = bundled_names()
    for candidate in DEFAULT_POLICIES:
        if candidate in bundled:
            return candidate
    if allow_stand:
        return STAND
    hint = "" if walking_only else f", or --policy {STAND} to stand up and hold the default pose"
    raise UserError(
        f"no walking policy is bundled yet (looked for {', '.join(DEFAULT_POLICIES)}); pass --policy NAME|PATH{hint}"
    )


def check_policy_files(name: str | Path) -> Path:
    """The checkpoint folder of ``name``; its ``config.json`` must be UTF-8 text (else named in one line)."""
    from eat_deploy.policy.base import resolve

    folder = resolve(name)
    check_text(folder / "config.json", "policy config")
    return folder


def resolve_policy(name: str | None, allow_stand_fallback: bool = False):
    """A policy object for a name, a path, ``stand``, or (None) the first bundled default."""
    from eat_deploy.policy.base import load_policy

    name = name or default_policy_name(allow_stand_fallback)
    check_policy_files(name)
    return load_policy(name)


def parse_embodiment(text: str) -> Embodiment:
    """``T,F,H`` in metres; a user error (one line) when it is not a valid body."""
    try:
        return Embodiment.parse(text)
    except EmbodimentError as exc:
        raise UserError(str(exc)) from None


def default_embodiment(policy=None) -> Embodiment:
    """The body a command uses when none is given (module docstring); STOCK without a policy."""
    if policy is None:
        return STOCK
    trained = getattr(policy, "config", {}).get("embodiment")
    if trained is not None:
        return Embodiment.from_sequence(trained)
    from eat_deploy.control.safety import embodiment_limit

    box = embodiment_limit(policy)
    if box is None:
        return STOCK
    for shape in (STOCK, PAPER_STOCK):  # the robot's own shape, else the paper's stock shape
        if box.contains(shape):
            return shape
    return Embodiment.from_sequence(box.centre())


def resolve_embodiment(embodiment: str | None, morphology: Path | None, policy=None, required: bool = False):
    """The body from --embodiment or --morphology (at most one), else :func:`default_embodiment`."""
    from eat_deploy.control.morphology import load_morphology

    if embodiment is not None and morphology is not None:
        raise UserError("give either --embodiment or --morphology, not both")
    if morphology is not None:
        check_text(morphology, "morphology record")
        return load_morphology(morphology)[0]
    if embodiment is not None:
        return parse_embodiment(embodiment)
    if required:
        raise UserError("say which robot this is: --embodiment T,F,H (metres) or --morphology FILE")
    return default_embodiment(policy)


def trained_shape_warning(policy, e: Embodiment) -> str | None:
    """A warning when a single-shape policy runs on another body; None otherwise, and None for a policy with a
    measured envelope: the controller's embodiment check says it then (one line, not two)."""
    from eat_deploy.control.safety import embodiment_limits

    trained = getattr(policy, "config", {}).get("embodiment")
    if trained is None or embodiment_limits(policy)[2] is not None:
        return None
    if max(abs(float(a) - float(b)) for a, b in zip(trained, e.to_list(), strict=True)) > 1e-6:
        return f"warning: policy {policy.name!r} was trained on {tuple(trained)}, the robot is {e}"
    return None


def check_command_fits(policy, command) -> None:
    """A fixed ``--command`` is for a command-conditioned policy only: for any other it would be silently ignored."""
    from eat_deploy.control.policy_step import ObsSpec

    if command is not None and not ObsSpec.of(policy).takes_command:
        raise UserError(f"--command: policy {getattr(policy, 'name', 'policy')!r} takes no velocity command (it "
                        "walks at its fixed 0.5 m/s); leave --command out or pick a command-conditioned policy")
