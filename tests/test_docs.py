"""The README and the docs pages: short, current, runnable, and free of development history.

* The README stays an overview (≤ 250 lines).
* Every generated block is what ``experiments/render_docs.py`` renders from the committed result
  files now, and a number changed in a result file changes the rendered page.
* Every ``python`` block runs (the README's in one namespace, each page's in its own), and says
  what it claims.
* Every ``python experiments/<script>.py`` command names a script and flags that exist.
* Every figure a page shows exists.
* No page holds development history: issue numbers, commit hashes in prose, accounts of earlier
  sessions or machine requests. History belongs in ``CHANGELOG.md`` and ``git log``.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(ROOT / "experiments"))
import render_docs  # noqa: E402

PAGES = [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]
"""Every page a user reads (the changelog page only includes ``CHANGELOG.md``)."""


def python_blocks(path: Path) -> list[str]:
    """The ``python`` code blocks of a Markdown page, in order."""
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def prose(text: str) -> str:
    """``text`` without its generated blocks (those are data: they may name commits)."""
    return render_docs.BLOCK.sub("", text)


def test_readme_is_an_overview():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines (at most 250)"
    text = "\n".join(lines)
    for must in ("## Quickstart", "## Main results", "## Layout", "## Citing", "docs/robot.md",
                 "realistic_matrix.png", "doi"):
        assert must in text, must
    # the Quickstart holds exactly two commands: install + main job, install + tests
    quick = text[text.index("## Quickstart"):text.index("## A first look")]
    commands = re.findall(r"```bash\n(.*?)```", quick, flags=re.S)
    assert [c.strip() for c in commands] == [
        "pip install . && python experiments/reproduce_paper.py --out results/paper",
        'pip install ".[test,bench]" && python -m pytest -q']


HISTORY = [
    (r"\bissues?\s*#?\d+", "an issue number"),
    (r"`[0-9a-f]{7,40}`", "a commit hash"),
    (r"\bcommit\s+[0-9a-f]{7,40}\b", "a commit hash"),
    (r"\bsessions?\b", "an account of a work session"),
    (r"\b(?:earlier|previous|old) (?:README|runs? of|figures|session)", "superseded figures"),
    (r"\bno (?:H100|GPU|machine) was given\b", "a machine request"),
    (r"\bre-run at\b", "a re-run account"),
    (r"(?-i:\bBENCHMARKS\.md\b)", "the old benchmark file"),
]
"""Patterns of development history that a user-facing page must not hold, with what each is."""


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pages_hold_no_development_history(page):
    text = prose(page.read_text())
    found = [(what, m.group(0)) for pattern, what in HISTORY
             for m in re.finditer(pattern, text, flags=re.I)]
    assert not found, found


def test_history_patterns_catch_what_they_name():
    """The history check can fail: each pattern catches a typical sentence."""
    samples = ["as issue 16 asked", "measured at `d772f7c`", "at commit 5deb7a6 the", "a later session",
               "the previous README printed", "no H100 was given", "re-run at the same code",
               "see BENCHMARKS.md"]
    for (pattern, _), sample in zip(HISTORY, samples):
        assert re.search(pattern, sample, flags=re.I), (pattern, sample)
    assert prose("a <!-- BEGIN GENERATED x -->\n`abc1234`\n<!-- END GENERATED x --> b") == "a  b"


def test_generated_blocks_are_current():
    """``render_docs.py --check`` passes: every table rendered from data matches the data."""
    assert render_docs.main(["--check"]) == 0


def test_every_page_block_names_a_known_renderer():
    names = [m.group("name") for page in PAGES for m in render_docs.BLOCK.finditer(page.read_text())]
    assert len(names) >= 20
    for name in names:
        assert name.partition(":")[0] in render_docs.RENDERERS, name
    with pytest.raises(ValueError, match="unknown generated block"):
        render_docs.render_block("no_such_table")
    with pytest.raises(ValueError, match="unknown study"):
        render_docs.render_block("provenance:no_such_study")


def test_a_changed_result_changes_the_rendered_page(tmp_path, monkeypatch):
    """Changing one number in a committed result file changes the page that shows it."""
    results = tmp_path / "results"
    shutil.copytree(render_docs.RESULTS, results)
    monkeypatch.setattr(render_docs, "RESULTS", results)
    before = {n: render_docs.render_block(n) for n in
              ("realistic_matrix", "paper_ice", "mc_summary:monte_carlo", "readme_results",
               "provenance:reproduce_paper")}
    path = results / "reproduce_paper" / "outcomes.json"
    doc = json.loads(path.read_text())
    cell = next(c for c in doc["realistic"] if (c["scenario"], c["controller"]) == ("step_down", "proposed"))
    cell["survival"] = 0.5
    doc["provenance"]["git_commit"] = "f" * 40
    path.write_text(json.dumps(doc))
    mc = results / "monte_carlo" / "summary.json"
    doc = json.loads(mc.read_text())
    doc["controllers"]["mtte"]["survival_rate"] += 0.01
    mc.write_text(json.dumps(doc))
    ice = results / "monte_carlo_paper_ice" / "deceleration" / "summary.json"
    doc = json.loads(ice.read_text())
    doc["controllers"]["pid"]["survival_wilson95"][1] += 0.01
    ice.write_text(json.dumps(doc))
    after = {n: render_docs.render_block(n) for n in before}
    assert re.search(r"\| step_down \|[^\n]*0\.500", after["realistic_matrix"])
    assert "`fffffff`" in after["provenance:reproduce_paper"]
    for name in before:
        assert after[name] != before[name], name


def test_renderers_format_as_documented():
    assert render_docs.sci(31_500_000.0) == "3.15e7" and render_docs.sci(None) == "–"
    assert render_docs.sci(float("nan")) == "–" and render_docs.sci(2.5e-3) == "2.50e-3"
    assert render_docs.grouped(1048576) == "1 048 576"
    assert render_docs.fixed(0.5, 2) == "0.50" and render_docs.fixed(math.inf, 1) == "–"
    assert render_docs.wall_time({"wall_time_s": 578.6}) == "579 s"
    assert render_docs.wall_time({"simulation_wall_time_s": 1.2, "realistic_wall_time_s": 2.0}) == "3 s"
    assert render_docs.wall_time({}) == "–"
    gpu = {"machine": {"gpu": "NVIDIA H100 80GB HBM3", "cpu": "x"}, "provenance": {}}
    assert render_docs.machine_of(gpu) == "NVIDIA H100 80GB HBM3"
    cpu = {"provenance": {"cpu": "AMD EPYC", "cores": 2, "machine": "x86_64"}}
    assert render_docs.machine_of(cpu) == "AMD EPYC, 2 cores"
    old = {"provenance": {"backend": "cpu", "cores": 2, "machine": "x86_64", "processor": "x86_64"}}
    assert render_docs.machine_of(old) == "2-core CPU (model not recorded)"
    assert render_docs.provenance_cells({"provenance": {}})[0] == "not recorded"


def test_a_missing_benchmark_is_shown_as_not_measured(tmp_path, monkeypatch):
    monkeypatch.setattr(render_docs, "BENCHMARKS", tmp_path)
    for kind in ("bench_runs", "bench_closed_loop", "bench_gradient", "bench_other", "bench_latency",
                 "tuning", "mc_scaling", "tuning_long"):
        assert "not measured" in render_docs.render_block(f"{kind}:gpu"), kind


def test_the_long_es_table_reads_the_main_target(tmp_path, monkeypatch):
    monkeypatch.setattr(render_docs, "BENCHMARKS", tmp_path)
    main = {"target_loss": 0.5, "checks": {"501": {
        "best_gradient_by_env_steps": ["windowed", 1000.0], "best_gradient_by_wall": ["windowed", 2.0]}}}

    def curve(losses):
        return [{"env_steps": 4000 * i, "wall_s": 8.0 * i, "heldout_exact_loss": v}
                for i, v in enumerate(losses)]

    long = {"config": {"budget_env_steps": 20000.0}, "provenance": {}, "curves": [
        {"method": "es_a", "n_params": 501, "seed": s, "curve": curve([1.0, 0.7, 0.45, 0.4])}
        for s in range(3)] + [{"method": "es_b", "n_params": 501, "seed": 0,
                               "curve": curve([1.0, 0.9, 0.8])}]}
    (tmp_path / "tuning_cpu.json").write_text(json.dumps(main))
    (tmp_path / "tuning_cpu_es_long.json").write_text(json.dumps(long))
    text = render_docs.render_block("tuning_long:cpu")
    # es_a first reaches 0.5 at 8000 env-steps, 16 s: 8x and 8x the gradient's 1000 and 2 s
    assert "| es_a | 3/3 | 8.00e3 | 16.0 | 0.4 | 8.0 | 8.0 |" in text
    # es_b never does: the ratio is bounded by the budget over the gradient's env-steps
    # (and the wall ratio by its whole run's wall time over the gradient's)
    assert "| es_b | 0/1 | not reached in 2.00e4 | not reached in 16 | 0.8 | > 20.0 | > 8.0 |" \
        in text


def test_docstrings_render_as_markdown():
    """docs/griffe_rst.py turns the docstrings' reST tables and roles into Markdown for the API
    reference: the robot-parameter table keeps its header and 14 fields, the frozen controller's
    headerless input table its 8 rows with continuation lines joined."""
    sys.path.insert(0, str(DOCS))
    import griffe_rst

    from twipjax.control.frozen import FrozenController
    from twipjax.dynamics import params

    md = griffe_rst.to_markdown(params.__doc__)
    rows = [line for line in md.splitlines() if line.startswith("|")]
    assert rows[0] == "| field | symbol | meaning |" and rows[1] == "|---|---|---|"
    assert len(rows) == 2 + 14 and "| ``r`` | r | wheel radius, m |" in rows
    assert "=====" not in md
    import inspect

    md = griffe_rst.to_markdown(inspect.getdoc(FrozenController.step))
    rows = [line for line in md.splitlines() if line.startswith("|")]
    assert len(rows) == 2 + 8 and rows[0] == "|  |  |"
    assert any(r.startswith("| ``wheel_angle_left/right`` | rad, each wheel's encoder") and
               "any offset is harmless." in r for r in rows)
    assert griffe_rst.to_markdown("see :func:`one_patch_surface` and :class:`~a.B`") == \
        "see `one_patch_surface` and `a.B`"
    assert griffe_rst.to_markdown("a\n=== ===\nno end") == "a\n=== ===\nno end"


def test_stale_block_is_reported_and_rewritten(tmp_path, monkeypatch, capsys):
    page = tmp_path / "page.md"
    block = "<!-- BEGIN GENERATED realistic_matrix -->\nstale\n<!-- END GENERATED realistic_matrix -->\n"
    page.write_text("# t\n\n" + block)
    monkeypatch.setattr(render_docs, "pages", lambda: [page])
    monkeypatch.setattr(render_docs, "ROOT", tmp_path)
    assert render_docs.main(["--check"]) == 1
    assert "page.md: realistic_matrix" in capsys.readouterr().out
    assert "stale" in page.read_text()  # --check changes nothing
    assert render_docs.main([]) == 0
    assert "stale" not in page.read_text() and "| solo_wheel |" in page.read_text()
    assert render_docs.main(["--check"]) == 0



def run_blocks(path: Path, ns: dict) -> dict:
    for i, code in enumerate(python_blocks(path)):
        exec(compile(code, f"{path.relative_to(ROOT)} python block {i}", "exec"), ns)
    return ns


def test_readme_python_runs_and_holds(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the snippets use repository-relative paths
    ns = run_blocks(ROOT / "README.md", {})
    printed = dict(re.findall(r"^(\w+) max \|pitch\| \(deg\): ([\d.]+)$", capsys.readouterr().out, re.M))
    assert float(printed["pid"]) > 50.0  # "PID falls on the ice"
    assert float(printed["proposed"]) < 15.0  # "the proposed limiter stays upright"
    traj = ns["traj"]
    assert np.asarray(traj.info.eta).shape[0] == np.asarray(traj.pitch).shape[0]


def test_guide_python_runs_and_holds(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    ns = run_blocks(DOCS / "guide" / "models.md", {})
    assert float(ns["state"].v) > 1.0  # 3 N·m a wheel forward from 1 m/s: it speeds up
    ns = run_blocks(DOCS / "guide" / "linear.md", {})
    assert float(np.degrees(np.max(ns["theta"]))) == pytest.approx(7.44, abs=0.005)
    ns = run_blocks(DOCS / "guide" / "sensing.md", {})
    assert float(np.max(np.abs(np.asarray(ns["traj"].pitch)))) < math.radians(50)  # upright
    ns = run_blocks(DOCS / "guide" / "frozen.md", {})
    assert ns["ctrl"].last_info["fault"] is None and ns["scheduled"].config.schedule is not None
    ns = run_blocks(DOCS / "guide" / "controllers.md", {})
    assert not bool(ns["traj"].fallen[-1]) and bool(ns["traj_off"].fallen[-1])  # as the page says
    assert float(ns["traj"].info["gate"].min()) < 0.5  # the traction layer acted on the ice
    ns = run_blocks(DOCS / "robot.md", {})
    assert ns["robot"].m_body == 12.0 and ns["path"].exists()
    ns = run_blocks(DOCS / "guide" / "tuning.md", {})
    assert ns["truncation"].window == 200 and int(ns["dropped"]) == 0  # the windowed gradient
    capsys.readouterr()


def test_every_page_with_python_is_run():
    """A page that gains a python block must be added to the tests above."""
    run = {"README.md", "docs/guide/models.md", "docs/guide/linear.md", "docs/guide/sensing.md",
           "docs/guide/frozen.md", "docs/guide/controllers.md", "docs/robot.md",
           "docs/guide/tuning.md"}
    with_python = {str(p.relative_to(ROOT)) for p in PAGES if python_blocks(p)}
    assert with_python == run


COMMAND = re.compile(r"python (experiments/[\w/]+\.py)((?:[ \t]+(?:\\\n)?[^\n|`;&#]*)*)")
"""A documented script call: the script and its argument text (continuation lines included)."""


def script_flags(script: Path, seen: set | None = None) -> set[str]:
    """The ``--flags`` a script's argument parser accepts: its own and those of the sibling
    modules it imports (``_switch_study``, ``chattering``, ...)."""
    seen = set() if seen is None else seen
    seen.add(script)
    text = script.read_text()
    flags = set(re.findall(r"add_argument\(\s*\"(--[\w-]+)\"", text)) | {"--help"}
    for name in re.findall(r"^(?:from|import) (\w+)", text, flags=re.M):
        sibling = script.parent / f"{name}.py"
        if sibling.exists() and sibling not in seen:
            flags |= script_flags(sibling, seen)
    return flags


def test_documented_commands_name_real_scripts_and_flags():
    seen = 0
    for page in PAGES:
        text = page.read_text()
        for m in COMMAND.finditer(text):
            script = ROOT / m.group(1)
            assert script.exists(), (page.name, m.group(1))
            flags = set(re.findall(r"(?<![\w-])(--[a-z][\w-]*)", m.group(2)))
            unknown = flags - script_flags(script)
            assert not unknown, (page.name, m.group(1), unknown)
            seen += 1
    assert seen >= 25


def test_figures_shown_by_the_pages_exist():
    shown = 0
    for page in PAGES:
        for link in re.findall(r"!\[[^\]]*\]\(([^)]+\.png)\)", page.read_text()):
            if page.name == "README.md":
                target = ROOT / link
            else:  # docs/hooks.py serves results/ and benchmarks/ at the site root
                rel = (page.parent / link).resolve().relative_to(DOCS)
                top, _, rest = str(rel).partition("/")
                target = {"results": ROOT / "experiments" / "results",
                          "benchmarks": ROOT / "benchmarks"}[top] / rest
            assert target.exists(), (page.name, link)
            shown += 1
    assert shown >= 8
