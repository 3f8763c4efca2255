"""The layers import one way only: lcm_types -> sim_twin -> calibration -> eat_deploy; inside eat_deploy
its folders do too (``EAT_DEPLOY_ORDER``), and no two files import each other, directly or round a circle.

Every module's imports are read with ``ast`` (module level and inside functions, ``import x``,
``from x import y``, relative imports and ``importlib.import_module("x")`` with a literal name),
so a lazy import inside a function counts like any other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the layers, lowest first; a module may import its own layer and the ones before it
LAYERS = ("lcm_types", "sim_twin", "calibration", "eat_deploy")
COMMANDS = "eat_deploy.commands"
#: eat_deploy's folders, lowest first; a module may import its own folder and the ones before it.
#: "" is the package's own modules (errors, exit codes, paths, LCM URLs, extras, streams, real-time);
#: "cli" is ``eat_deploy/cli.py``, the app that mounts every command (``cli_common.py`` sits with the commands).
EAT_DEPLOY_ORDER = (
    "",  # the shared basics
    "policy",  # policies and their checkpoints: what runs, wherever it runs
    "data",  # the expert dataset format and its reader
    "live",  # the Foxglove view of the wire (reads LCM bytes; knows no controller or guard)
    "control",  # run's loop: state intake, policy step, safety, commands, telemetry (plugs the live view in)
    "guard",  # the guard on the robot's computer: checks and forwards run's commands (reuses control's checks)
    "learning",  # training, evaluation, experts, dataset collection (rolls policies out through control's step)
    "evolve",  # the morphology-evolution wizard (launches runs)
    "faults",  # the fault-injection suite (runs run and the guard, and evolve's hardware launcher)
    "replay",  # log tools: summary, export, policy check, the own estimate again
    "bench",  # benchmarks of the loop, the twin and the estimator
    "commands",  # the CLI commands: parse, call the library, print
    "cli",
)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """(line, imported module) for every import in ``source``, anywhere in the file."""
    package = module if is_package else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            out.append((node.lineno, target))
            # `from pkg import mod` may import a submodule: count pkg.mod too
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names if a.name != "*"]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value))
    return out


def layer_of(module: str) -> int | None:
    top = module.split(".")[0]
    return LAYERS.index(top) if top in LAYERS else None


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    here = layer_of(module)
    found = {(line, ".".join(target.split(".")[:2])) for line, target in imports_of(source, module, is_package)
             if (there := layer_of(target)) is not None and there > here}
    return [f"{module}:{line} imports {target}" for line, target in sorted(found)]


def command_imports(source: str, module: str) -> list[str]:
    if not module.startswith(COMMANDS + "."):
        return []
    depth = len(COMMANDS.split(".")) + 1  # eat_deploy.commands.<command>
    found = {(line, ".".join(target.split(".")[:depth])) for line, target in imports_of(source, module)
             if target.startswith(COMMANDS + ".")}
    return [f"{module}:{line} imports {target}" for line, target in sorted(found) if target != module]


def folder_of(module: str) -> str | None:
    """The ``EAT_DEPLOY_ORDER`` entry of an eat_deploy module (None outside eat_deploy)."""
    parts = module.split(".")
    if parts[0] != "eat_deploy":
        return None
    if len(parts) == 1:
        return ""
    if parts[1] == "cli":
        return "cli"
    if parts[1] == "cli_common":
        return "commands"
    return parts[1] if (ROOT / "eat_deploy" / parts[1]).is_dir() else ""


def upward_inside(source: str, module: str, is_package: bool = False) -> list[str]:
    """Imports of a higher eat_deploy folder (``EAT_DEPLOY_ORDER``) by an eat_deploy module."""
    here = folder_of(module)
    if here is None:
        return []
    found = set()
    for line, target in imports_of(source, module, is_package):
        there = folder_of(target)
        if there is not None and EAT_DEPLOY_ORDER.index(there) > EAT_DEPLOY_ORDER.index(here):
            found.add((line, ".".join(target.split(".")[:3])))
    return [f"{module}:{line} imports {target}" for line, target in sorted(found)]


def import_graph(sources: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """module -> the project modules it imports (module level or in a function), from {module: (source,
    is_package)}; ``from pkg import name`` counts as pkg.name where that is a module, else as pkg."""
    graph = {}
    for module, (source, is_package) in sources.items():
        targets = set()
        for _, target in imports_of(source, module, is_package):
            parts = target.split(".")
            while parts and ".".join(parts) not in sources:
                parts.pop()
            if parts and (found := ".".join(parts)) != module:
                targets.add(found)
        graph[module] = targets
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The circles of the graph: its strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def project_modules() -> list[tuple[str, Path]]:
    files = [p for layer in LAYERS for p in sorted((ROOT / layer).rglob("*.py"))]
    assert len(files) > 50, "the project's modules were not found"
    return [(module_name(p), p) for p in files]


def test_no_module_imports_a_higher_layer():
    bad = [v for m, p in project_modules() for v in upward_imports(p.read_text(), m, p.name == "__init__.py")]
    assert bad == []


def test_every_eat_deploy_folder_has_its_place():
    folders = {p.parent.name for p in (ROOT / "eat_deploy").glob("*/__init__.py")}
    assert folders and folders <= set(EAT_DEPLOY_ORDER), folders - set(EAT_DEPLOY_ORDER)


def test_no_eat_deploy_module_imports_a_higher_folder():
    bad = [v for m, p in project_modules() for v in upward_inside(p.read_text(), m, p.name == "__init__.py")]
    assert bad == []


def test_no_files_import_each_other_round_a_circle():
    graph = import_graph({m: (p.read_text(), p.name == "__init__.py") for m, p in project_modules()})
    assert import_cycles(graph) == []


def test_no_command_imports_another_command():
    commands = [(m, p) for m, p in project_modules() if m.startswith(COMMANDS + ".")]
    assert len(commands) >= 5
    bad = [v for m, p in commands for v in command_imports(p.read_text(), m)]
    assert bad == []


@pytest.mark.parametrize("source, module, caught", [
    ("from calibration import DATA_DIR", "sim_twin.embodiment", True),
    ("def f():\n    import eat_deploy.replay.reader\n", "calibration.twin_id", True),  # inside a function
    ("import importlib\nimportlib.import_module('eat_deploy.cli')", "sim_twin.server", True),
    ("from ..replay import reader", "calibration.sub.mod", False),  # resolves to calibration.replay
    ("from sim_twin import robot", "calibration.twin_id", False),  # downward: allowed
    ("import numpy, lcm", "lcm_types.fast", False),
])
def test_the_checker_catches_upward_imports(source, module, caught):
    assert bool(upward_imports(source, module)) is caught


def test_the_checker_catches_a_command_importing_a_command():
    src = "def f():\n    from eat_deploy.commands.run import open_lcm\n"
    assert command_imports(src, "eat_deploy.commands.demo") == ["eat_deploy.commands.demo:2 imports "
                                                               "eat_deploy.commands.run"]
    assert command_imports("from eat_deploy.commands import run", "eat_deploy.commands.demo") != []
    assert command_imports("from eat_deploy.control import safety", "eat_deploy.commands.run") == []
    assert command_imports("from eat_deploy.commands.run import x", "eat_deploy.replay.summary") == []


@pytest.mark.parametrize("source, module, caught", [
    ("from eat_deploy.guard.modes import Mode", "eat_deploy.control.guard_link", True),
    ("def f():\n    from eat_deploy.control import safety\n", "eat_deploy.live.scene", True),  # inside a function
    ("from ..learning.experts import registry", "eat_deploy.data.collect", True),  # relative
    ("from eat_deploy.cli_common import Json", "eat_deploy.control.steering", True),  # cli_common: the commands'
    ("from eat_deploy.control import safety", "eat_deploy.guard.guard", False),  # downward
    ("from eat_deploy.errors import UserError", "eat_deploy.policy.base", False),  # the basics
    ("from eat_deploy.cli_common import Json", "eat_deploy.commands.run", False),
    ("from sim_twin import robot", "eat_deploy.live.scene", False),  # another layer: test above
])
def test_the_checker_catches_an_upward_import_inside_eat_deploy(source, module, caught):
    assert bool(upward_inside(source, module)) is caught


def test_the_checker_catches_a_circle_of_files():
    def graph(**sources):
        return import_graph({m.replace("_", "."): (src, False) for m, src in sources.items()})

    # a -> b -> c -> a, the last through an import inside a function
    circle = graph(p_a="import p.b", p_b="from p.c import x", p_c="def f():\n    from p import a\n")
    assert import_cycles(circle) == [["p.a", "p.b", "p.c"]]
    assert import_cycles(graph(p_a="import p.b", p_b="import p.c", p_c="import os")) == []
    assert import_cycles(graph(p_a="from p.b import name", p_b="from p.a import other")) == [["p.a", "p.b"]]
