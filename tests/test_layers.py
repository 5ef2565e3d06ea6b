"""The package's layers import downward only (docs/contributing.md, "Layers").

Every ``import`` and ``from ... import`` in ``twipjax/`` (module level or inside a function, as
parsed) is checked against the layer order: utilities (``smoothing``, ``jsonio``), then
``dynamics``, ``control``, ``sim`` and ``scenarios``, ``optimize``, ``studies`` and last ``cli``.
A module may import its own layer or a lower one; no module of the package imports
``experiments``.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "twipjax"
LAYERS = {"smoothing": 0, "jsonio": 0, "dynamics": 1, "control": 2, "sim": 3, "scenarios": 3,
          "optimize": 4, "studies": 5, "cli": 6, "__main__": 6}
"""Layer of each top-level module or subpackage of ``twipjax`` (higher imports lower)."""


def layer_of(module: str):
    """The layer of a dotted ``twipjax`` module name; None for the package root or outside it."""
    parts = module.split(".")
    if parts[0] != "twipjax" or len(parts) == 1:
        return None
    if parts[1] not in LAYERS:
        raise KeyError(f"{module}: no layer assigned (add it to LAYERS and to the contributing "
                       "page's layer rule)")
    return LAYERS[parts[1]]


def imports_of(path: Path, package: str):
    """``(line, imported module)`` of every import in ``path`` (relative ones resolved)."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                yield node.lineno, ".".join(base + ([node.module] if node.module else []))
            elif node.module:
                yield node.lineno, node.module


def module_name(path: Path, base: Path) -> str:
    parts = path.relative_to(base).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def violations(root: Path = PACKAGE):
    """``[(file:line, importer, imported)]`` of every upward import in the package ``root``."""
    base = root.parent
    out = []
    for path in sorted(root.rglob("*.py")):
        name = module_name(path, base)
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        mine = layer_of(name)
        for line, target in imports_of(path, package):
            if target.split(".")[0] == "experiments":
                out.append((f"{path.relative_to(base)}:{line}", name, target))
                continue
            theirs = layer_of(target)
            if mine is not None and theirs is not None and theirs > mine:
                out.append((f"{path.relative_to(base)}:{line}", name, target))
    return out


def test_every_import_goes_downward():
    assert violations() == []


def test_the_rule_catches_an_upward_import(tmp_path):
    """A ``sim`` module that imports ``optimize`` (the import this rule was written for) and a
    ``dynamics`` module that imports ``control`` are both reported, with file and line."""
    package = tmp_path / "twipjax"
    (package / "dynamics").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "dynamics" / "__init__.py").write_text("")
    (package / "sim.py").write_text(
        "import jax\nfrom twipjax.optimize.gradient_estimators import stop_gradient_where\n")
    (package / "dynamics" / "plant.py").write_text(
        "def f():\n    from ..control import controller\n    return controller\n")
    found = violations(package)
    assert ("twipjax/sim.py:2", "twipjax.sim", "twipjax.optimize.gradient_estimators") in found
    assert ("twipjax/dynamics/plant.py:2", "twipjax.dynamics.plant", "twipjax.control") in found
    assert len(found) == 2


def test_an_unassigned_subpackage_is_refused():
    with pytest.raises(KeyError, match="no layer assigned"):
        layer_of("twipjax.newthing.module")
