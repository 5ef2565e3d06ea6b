"""Load an ``experiments/`` script as a module, for the tests that call its functions."""

import importlib.util
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load_script(name: str, module_name: str | None = None):
    """``experiments/<name>.py`` executed as a fresh module named ``module_name`` (default
    ``experiments_<name>``)."""
    spec = importlib.util.spec_from_file_location(module_name or f"experiments_{name}",
                                                  EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
