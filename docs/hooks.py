"""mkdocs hook: serve the committed figures from where the studies write them.

Figures live beside the result file whose provenance they share (``experiments/results/<study>/``
and ``benchmarks/``), not in a copy under ``docs/``. This hook adds every PNG there to the site
as ``results/<study>/<name>.png`` and ``benchmarks/<name>.png``, so pages link them with relative
paths and ``mkdocs build --strict`` checks the links.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
FIGURE_DIRS = {"results": ROOT / "experiments" / "results", "benchmarks": ROOT / "benchmarks"}


def on_files(files, config):
    for prefix, folder in FIGURE_DIRS.items():
        for png in sorted(folder.rglob("*.png")):
            uri = f"{prefix}/{png.relative_to(folder).as_posix()}"
            files.append(File.generated(config, uri, abs_src_path=str(png)))
    return files
