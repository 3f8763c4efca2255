"""The layers import one way only: lcm_types -> sim_twin -> calibration -> eat_deploy.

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


def project_modules() -> list[tuple[str, Path]]:
    files = [p for layer in LAYERS for p in sorted((ROOT / layer).rglob("*.py"))]
    assert len(files) > 50, "the project's modules were not found"
    return [(module_name(p), p) for p in files]


def test_no_module_imports_a_higher_layer():
    bad = [v for m, p in project_modules() for v in upward_imports(p.read_text(), m, p.name == "__init__.py")]
    assert bad == []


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
