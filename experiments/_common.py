"""Shared helpers of the experiment scripts: provenance, atomic outputs, robot loading."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import twipjax
from twipjax.dynamics.params import paper_robot, robot_from_dict
from twipjax.jsonio import read_json


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict:
    import jax

    return {
        "twipjax_version": twipjax.__version__,
        "git_commit": git_commit(),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
    }


def f32(tree):
    """A pytree with its floating-point leaves as float32 jax arrays (integer and bool leaves kept)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jax.tree.map(lambda x: jnp.asarray(x) if np.asarray(x).dtype.kind in "iub"
                        else jnp.asarray(x, jnp.float32), tree)


def load_robot(path: str | None):
    """The paper's robot, or a robot JSON document (``twipjax.robot`` schema)."""
    return paper_robot() if path is None else robot_from_dict(read_json(path))
