"""Shared helpers of the experiment scripts: provenance, atomic outputs, robot loading."""

from __future__ import annotations

import platform
import subprocess
from pathlib import Path

import twipjax
from twipjax.dynamics.params import paper_robot, robot_from_dict
from twipjax.jsonio import read_json


def repo_relative(path) -> str | None:
    """``path`` relative to the repository when it lies inside it, else as given (a result file
    names no scratch folder of the machine that made it); ``None`` stays ``None``."""
    if path is None:
        return None
    root = Path(__file__).resolve().parents[1]
    try:
        return str(Path(path).resolve().relative_to(root))
    except ValueError:
        return str(path)


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance() -> dict:
    """Where a result came from: code (version, commit), machine (CPU model, cores, GPU model,
    load), date (UTC) and the command that wrote it. Written into every result file; the docs
    read each figure's provenance from here."""
    import datetime
    import os
    import shlex
    import sys

    import jax

    gpus = [d.device_kind for d in jax.devices() if d.platform == "gpu"]
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "twipjax_version": twipjax.__version__,
        "git_commit": git_commit(),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": shlex.join(["python", *sys.argv]),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "gpu": gpus[0] if gpus else None,
        "load_average_1_5_15": load,
    }


def f32(tree):
    """A pytree with its floating-point leaves as float32 jax arrays (integer and bool leaves kept)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jax.tree.map(lambda x: jnp.asarray(x) if np.asarray(x).dtype.kind in "iub"
                        else jnp.asarray(x, jnp.float32), tree)


def array_digest(arrays: dict) -> str:
    """SHA-256 over named arrays (name, dtype, shape and bytes, in sorted name order)."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_npz_with_digest(path, arrays: dict):
    """Write ``arrays`` to ``path`` atomically as .npz with a ``sha256`` member over them."""
    import io

    import numpy as np

    from twipjax.jsonio import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, sha256=np.array(array_digest(arrays)), **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def read_npz_with_digest(path) -> dict:
    """The arrays of a file :func:`write_npz_with_digest` wrote; ``ValueError`` (naming the file
    and what is wrong) if it is truncated, unreadable, or its contents do not match the digest."""
    import zipfile

    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path}: unreadable or truncated ({type(e).__name__}: {e})") from None
    stored = arrays.pop("sha256", None)
    if stored is None:
        raise ValueError(f"{path}: no checksum (written by an older twipjax, or damaged)")
    if str(stored) != array_digest(arrays):
        raise ValueError(f"{path}: checksum mismatch: the file was modified or damaged")
    return arrays


def load_robot(path: str | None):
    """The paper's robot, or a robot JSON document (``twipjax.robot`` schema)."""
    return paper_robot() if path is None else robot_from_dict(read_json(path))
