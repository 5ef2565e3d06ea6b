"""Griffe extension: render the reStructuredText parts of twipjax's docstrings as Markdown.

The docstrings are written in the reST flavour of the JAX libraries (``code``, simple tables,
``:func:`name``` roles). mkdocstrings renders docstrings as Markdown, so this extension rewrites
each docstring, as it is loaded, before rendering: simple tables become Markdown tables and roles
become code spans. The source stays as it is.
"""

from __future__ import annotations

import re

try:
    from griffe import Extension
except ImportError:  # the converter is usable (and tested) without the docs extra
    Extension = object

BORDER = re.compile(r"^(\s*)=+(?:\s+=+)+\s*$")
ROLE = re.compile(r":(?:func|class|meth|mod|attr|data|exc|obj|const):`~?([^`]+)`")


def _cells(line: str, starts: list[int]) -> list[str]:
    return [line[s:starts[k + 1]].strip() if k + 1 < len(starts) else line[s:].strip()
            for k, s in enumerate(starts)]


def _rows(lines: list[str], starts: list[int]) -> list[list[str]]:
    """Table rows; a line whose first column is blank continues the row above."""
    rows: list[list[str]] = []
    for line in lines:
        cells = _cells(line, starts)
        if rows and not cells[0]:
            rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], cells)]
        else:
            rows.append(cells)
    return rows


def simple_tables_to_markdown(text: str) -> str:
    """Every reST simple table in ``text`` as a Markdown table (a headerless one gets an empty
    header row)."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = BORDER.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent = m.group(1)
        starts = [g.start() for g in re.finditer(r"=+", lines[i])]
        j = next((k for k in range(i + 1, len(lines)) if BORDER.match(lines[k])), None)
        if j is None:  # not a table after all
            out.append(lines[i])
            i += 1
            continue
        k = j + 1
        while k < len(lines) and lines[k].strip() and not BORDER.match(lines[k]):
            k += 1
        if k < len(lines) and BORDER.match(lines[k]):
            header, body, end = _rows(lines[i + 1:j], starts)[0], _rows(lines[j + 1:k], starts), k
        else:
            header, body, end = [""] * len(starts), _rows(lines[i + 1:j], starts), j
        def row(cells):
            return indent + "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"
        out += ["", row(header), indent + "|" + "---|" * len(starts), *map(row, body), ""]
        i = end + 1
    return "\n".join(out)


def to_markdown(text: str) -> str:
    """A docstring with its reST tables and roles rewritten as Markdown."""
    return ROLE.sub(r"`\1`", simple_tables_to_markdown(text))


class RstToMarkdown(Extension):
    """Rewrite every loaded docstring with :func:`to_markdown`."""

    def on_instance(self, *, obj, **kwargs):  # noqa: D102 (griffe's hook)
        if obj.docstring is not None:
            obj.docstring.value = to_markdown(obj.docstring.value)
