"""The package import rule (DESIGN): ``viewer``, ``teleop``, ``calibration`` and ``fp3`` may import ``robot``;
``robot`` imports none of them; nothing in ``teleop``, ``viewer`` or ``calibration`` imports ``fp3``.

Read from the source (every module's AST), so a function-level lazy import, an ``importlib.import_module``
call with a literal name and a lazy re-export table (``_EXPORTS``) count as much as a top-level import.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: package -> the top-level packages of this project it must never import
FORBIDDEN = {
    "teleop": {"fp3"},
    "viewer": {"fp3"},
    "calibration": {"fp3"},
    "robot": {"fp3", "teleop", "viewer", "calibration"},
}
_IMPORT_CALLS = {"import_module", "__import__", "find_spec"}


def imported_modules(source: str, *, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``, wherever it sits (module, function,
    class, ``try``), with relative imports resolved against ``package``."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: max(1, len(package.split(".")) - node.level + 1)]
                out.append((node.lineno, ".".join(base + ([node.module] if node.module else []))))
            else:
                out.append((node.lineno, node.module or ""))
        elif isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in _IMPORT_CALLS and node.args and isinstance(node.args[0], ast.Constant):
                if isinstance(node.args[0].value, str):
                    out.append((node.lineno, node.args[0].value))
        elif isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets
        ):
            if isinstance(node.value, ast.Dict):
                out += [
                    (node.lineno, v.value)
                    for v in node.value.values
                    if isinstance(v, ast.Constant) and isinstance(v.value, str)
                ]
    return out


def violations(package: str) -> list[str]:
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        mod = ".".join(path.relative_to(REPO).with_suffix("").parts)
        pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        pkg = pkg.removesuffix(".__init__")
        for line, name in imported_modules(path.read_text(), package=pkg):
            if name.split(".")[0] in FORBIDDEN[package]:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    return bad


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_import_runs_back_up_the_house(package: str) -> None:
    assert (REPO / package / "__init__.py").is_file()
    assert violations(package) == []


def test_the_scanner_sees_every_kind_of_import() -> None:
    # Without this, an empty scanner would pass the test above.
    src = '''
import fp3
import numpy as np, fp3.model.policy
from fp3.data import raw
def f():
    from fp3.runner.chunk import ActionChunk
    try:
        import fp3.cli
    except ImportError:
        pass
class C:
    def m(self):
        import importlib
        return importlib.import_module("fp3.commands.demo")
_EXPORTS = {"RawEpisode": "fp3.data.raw", "Action": "robot.types"}
from . import sibling
from .. import up
"""docstring naming fp3.data.raw is not an import"""
'''
    names = [n for _, n in imported_modules(src, package="teleop.sub")]
    fp3 = [n for n in names if n.split(".")[0] == "fp3"]
    want = ["fp3", "fp3.model.policy", "fp3.data", "fp3.runner.chunk", "fp3.cli", "fp3.commands.demo"]
    want.append("fp3.data.raw")
    assert sorted(fp3) == sorted(want)
    assert "teleop.sub" in names and "teleop" in names and "robot.types" in names
