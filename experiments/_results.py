"""The committed results the docs quote, and the ``--check`` mode that regenerates them.

Each study's script writes a small JSON of the figures the docs print; the copy committed
under ``experiments/results/<study>/`` is what ``tests/test_docs_numbers.py`` and
``experiments/render_docs.py`` compare and render the docs with. ``--check`` re-runs a study
and compares its fresh JSON with the committed one:
every key, every boolean and integer exactly, every float to ``RTOL`` (the runs are
bit-reproducible on one machine and code; the tolerance only absorbs another CPU's last bits),
except the keys in ``VOLATILE`` (timings, memory, provenance), which measure the machine rather
than the study. Any difference is printed with its JSON path and the exit status is 1.
"""

from __future__ import annotations

import math
from pathlib import Path

from twipjax.jsonio import read_json

COMMITTED = Path(__file__).resolve().parent / "results"
"""experiments/results/: one folder per study."""
RTOL = 1e-6
ATOL = 1e-12
VOLATILE = frozenset({
    "provenance", "git_commit", "wall_time_s", "training_wall_time_s", "run_time_s",
    "gradient_wall_time_s", "env_steps_per_s", "peak_host_rss_mb", "random_same_wall_time",
    "devices",
})
"""Keys whose values depend on the machine, its load or the checkout, not on the study."""


def add_check_argument(ap, committed: Path) -> None:
    """``--check [FILE]``: compare the run's JSON with ``FILE`` (default: the committed one)."""
    ap.add_argument("--check", nargs="?", type=Path, const=committed, default=None,
                    metavar="FILE",
                    help="after the run, compare its JSON with FILE (default "
                         f"{committed.relative_to(COMMITTED.parent.parent)}); exit 1 on a "
                         "difference (timings, memory and provenance are not compared)")


def differences(new, old, path: str = "$") -> list[str]:
    """Where two JSON values differ (``VOLATILE`` keys skipped), one line per difference."""
    if isinstance(new, dict) and isinstance(old, dict):
        out = []
        for k in sorted(set(new) | set(old)):
            if k in VOLATILE:
                continue
            if k not in new or k not in old:
                out.append(f"{path}.{k}: only in the {'committed' if k in old else 'new'} file")
            else:
                out += differences(new[k], old[k], f"{path}.{k}")
        return out
    if isinstance(new, list) and isinstance(old, list):
        if len(new) != len(old):
            return [f"{path}: {len(new)} items, committed {len(old)}"]
        return [d for i, (a, b) in enumerate(zip(new, old)) for d in differences(a, b, f"{path}[{i}]")]
    if isinstance(new, float) or isinstance(old, float):
        if isinstance(new, (int, float)) and isinstance(old, (int, float)) \
                and not isinstance(new, bool) and not isinstance(old, bool) \
                and (math.isclose(new, old, rel_tol=RTOL, abs_tol=ATOL)
                     or (math.isnan(new) and math.isnan(old))):
            return []
        return [f"{path}: {new!r}, committed {old!r}"]
    return [] if (type(new) is type(old) and new == old) else [f"{path}: {new!r}, committed {old!r}"]


def check(written: Path, committed: Path) -> None:
    """Compare the file a run just wrote with the committed one; ``SystemExit(1)`` if they differ."""
    if Path(written).resolve() == Path(committed).resolve():
        raise SystemExit(f"--check: the run overwrote {committed} itself; give another --out")
    diffs = differences(read_json(written), read_json(committed))
    if diffs:
        print(f"--check: {written} differs from {committed} in {len(diffs)} place(s):")
        for d in diffs[:50]:
            print("  " + d)
        raise SystemExit(1)
    print(f"--check: {written} matches {committed} (timings and provenance not compared)")
