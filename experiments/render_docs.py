"""Render the docs' generated blocks from the committed result files.

    python experiments/render_docs.py            # rewrite every generated block in place
    python experiments/render_docs.py --check    # exit 1, naming each stale block, if any differs

A generated block is the text between ``<!-- BEGIN GENERATED name -->`` and
``<!-- END GENERATED name -->`` in ``README.md`` or a page under ``docs/``. ``name`` picks a
renderer of ``RENDERERS`` (``kind`` or ``kind:argument``), which reads committed JSON only:
``experiments/results/<study>/*.json`` and ``benchmarks/*.json``. Nothing here simulates, so a
re-render is instant and a number changed in a result file changes the page (the test suite runs
``--check``). Provenance (commit, date, machine, command) is read from each file's
``provenance`` field; a field a file does not record is printed as "not recorded". A figure that
was never measured (no result file) is printed as "not measured".
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
BENCHMARKS = ROOT / "benchmarks"

BLOCK = re.compile(r"(<!-- BEGIN GENERATED (?P<name>[\w:./-]+) -->\n)(?P<body>.*?)"
                   r"(<!-- END GENERATED (?P=name) -->)", re.S)
"""A generated block: its opening marker, body and closing marker (same name)."""

STUDY_FILES = {
    "linear_analysis": ["linear_analysis/linear_analysis.json"],
    "reproduce_paper": ["reproduce_paper/outcomes.json"],
    "sensor_tolerance": ["sensor_tolerance/tolerance.json"],
    "monte_carlo": ["monte_carlo/summary.json"],
    "tune": ["tune/summary.json", "tune/heldout_paper/summary.json",
             "tune/heldout_frozen_default/summary.json", "tune/heldout_tuned/summary.json"],
    "tune_full": ["tune_full/summary.json", "yaw_gains_heldout/summary.json"],
    "chattering": ["chattering/results.json"],
    "adaptive_threshold": ["adaptive_threshold/results.json"],
    "worst_case": ["worst_case/results.json"],
    "monte_carlo_paper_ice": ["monte_carlo_paper_ice/acceleration/summary.json",
                              "monte_carlo_paper_ice/deceleration/summary.json"],
}
"""The committed result files of each study, relative to ``experiments/results/``."""

CONTROLLERS = ("pid", "mtte", "proposed")
SCENARIOS = ("acceleration", "deceleration", "step_down", "solo_wheel")
PAPER_OUTCOME = {"acceleration": "falls / falls / upright", "deceleration": "falls / falls / upright",
                 "step_down": "large pitch / – / smallest pitch", "solo_wheel": "falls / falls / upright"}
"""What the paper reports for each scenario (pid / mtte / proposed), from its §4."""


def load(path: Path) -> dict:
    """A committed JSON document (``ValueError`` naming the file if it is not a JSON object)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: {e}") from e
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a JSON object")
    return doc


def sci(x: float | None, digits: int = 3) -> str:
    """``x`` in the docs' scientific notation (``3.15e7``), or "–" for a missing value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    mantissa, exponent = f"{x:.{digits - 1}e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def fixed(x: float | None, decimals: int) -> str:
    """``x`` with ``decimals`` decimals, or "–" for a missing value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{decimals}f}"


def grouped(n: int) -> str:
    """An integer with thin groups of three digits ("1 048 576")."""
    return f"{n:,}".replace(",", " ")


def machine_of(doc: dict) -> str:
    """The machine a result file was measured on, from its provenance (and a benchmark's
    ``machine`` field): the GPU's model name on a GPU run, else the CPU's model and cores."""
    prov = doc.get("provenance", {})
    mach = doc.get("machine", {}) if isinstance(doc.get("machine"), dict) else {}
    gpu = mach.get("gpu") or prov.get("gpu")
    if gpu:
        return gpu
    cpu = mach.get("cpu") or prov.get("cpu")
    cores = mach.get("cores") or prov.get("cores")
    if cpu and cpu != prov.get("machine"):
        return f"{cpu}, {cores} cores" if cores else cpu
    cores = f"{cores}-core " if cores else ""
    return f"{cores}{prov.get('backend', 'cpu').upper()} (model not recorded)"


def provenance_cells(doc: dict) -> tuple[str, str, str, str]:
    """(commit, date, machine, command) of a result file, "not recorded" where it has none."""
    prov = doc.get("provenance", {})
    commit = prov.get("git_commit")
    date = prov.get("date_utc")
    command = prov.get("command")
    return (f"`{commit[:7]}`" if commit else "not recorded",
            date[:10] if date else "not recorded",
            machine_of(doc),
            f"`{command}`" if command else "not recorded")


WALL_TIME_KEYS = ("wall_time_s", "training_wall_time_s")
"""Keys of a result file's total wall time, in order of preference."""


def wall_time(doc: dict) -> str:
    """A result file's wall time ("579 s"), the reproduction's two stages summed, or "–"."""
    for key in WALL_TIME_KEYS:
        if isinstance(doc.get(key), (int, float)):
            return f"{doc[key]:.0f} s"
    stages = [doc.get(k) for k in ("simulation_wall_time_s", "realistic_wall_time_s")]
    if all(isinstance(v, (int, float)) for v in stages):
        return f"{sum(stages):.0f} s"
    return "–"


def render_provenance(study: str) -> str:
    """A table of where each committed result file of ``study`` came from."""
    if study not in STUDY_FILES:
        raise ValueError(f"unknown study {study!r}; known: {sorted(STUDY_FILES)}")
    lines = ["| result file | commit | date (UTC) | machine | wall time | command |",
             "|---|---|---|---|---|---|"]
    for rel in STUDY_FILES[study]:
        doc = load(RESULTS / rel)
        commit, date, mach, command = provenance_cells(doc)
        load1 = (doc.get("provenance", {}).get("load_average_1_5_15") or [None])[0]
        if load1 is not None:
            mach += f", load {load1:.1f}"
        if doc.get("provenance", {}).get("machine_note"):
            mach += f"; {doc['provenance']['machine_note'].split(', as recorded')[0]}"
        lines.append(f"| `experiments/results/{rel}` | {commit} | {date} | {mach} | {wall_time(doc)} | "
                     f"{command} |")
    return "\n".join(lines)


def interval_text(rate: float, interval, decimals: int, bold: bool = False) -> str:
    """A survival rate with its Wilson 95 % interval at ``decimals``: "0.781 [0.61, 0.89]"."""
    text = f"{rate:.3f}"
    return f"{'**' + text + '**' if bold else text} [{interval[0]:.{decimals}f}, {interval[1]:.{decimals}f}]"


def survival_cell(cell: dict, bold: bool = False) -> str:
    """A realistic-matrix cell (32 trials): "0.781 [0.61, 0.89]"."""
    return interval_text(cell["survival"], cell["survival_ci95"], 2, bold)


def task_cell(cell: dict, bold: bool = False) -> str:
    """A realistic-matrix cell's task outcome (32 trials): "0.812 [0.65, 0.91]"."""
    return interval_text(cell["task_rate"], cell["task_ci95"], 2, bold)


def render_realistic_matrix(_: str = "") -> str:
    """The paper's 4 × 3 matrix under realistic sensors, from ``outcomes.json["realistic"]``:
    each cell's task outcome and survival (bold: the one best task rate of a row)."""
    doc = load(RESULTS / "reproduce_paper" / "outcomes.json")
    cells = {(c["scenario"], c["controller"]): c for c in doc["realistic"]}
    trials = {c["trials"] for c in doc["realistic"]}
    lines = ["| scenario | pid: task / survival | mtte: task / survival | "
             "proposed: task / survival | paper (pid / mtte / proposed) |",
             "|---|---|---|---|---|"]
    for s in SCENARIOS:
        best = max(cells[(s, c)]["task_rate"] for c in CONTROLLERS)
        unique = sum(cells[(s, k)]["task_rate"] == best for k in CONTROLLERS) == 1
        row = [f"{task_cell(cells[(s, c)], cells[(s, c)]['task_rate'] == best and best > 0 and unique)}"
               f" / {survival_cell(cells[(s, c)])}" for c in CONTROLLERS]
        lines.append(f"| {s} | {' | '.join(row)} | {PAPER_OUTCOME[s]} |")
    lines.append("")
    lines.append(f"Task done (upright, drove and tracked: [the task outcome](monte_carlo.md#the-task-"
                 f"outcome)) / survival of {'/'.join(str(t) for t in sorted(trials))} seeded "
                 "trials per cell, Wilson 95 % intervals.")
    return "\n".join(lines)


def render_attitude_gate(_: str = "") -> str:
    """The step_down row with the gated filter of ``realistic_sensors()`` and with the simple one."""
    doc = load(RESULTS / "reproduce_paper" / "outcomes.json")
    rows = {"gated (`realistic_sensors()`)": doc["realistic"],
            "simple (`attitude_accel_gate = 0`)": doc["realistic_ungated_attitude"]}
    lines = ["| step_down, attitude filter | pid | mtte | proposed |", "|---|---|---|---|"]
    for label, cells in rows.items():
        by = {c["controller"]: c for c in cells if c["scenario"] == "step_down"}
        lines.append(f"| {label} | {' | '.join(survival_cell(by[c]) for c in CONTROLLERS)} |")
    return "\n".join(lines)


def render_paper_outcomes(_: str = "") -> str:
    """One line per scenario: who falls with ideal sensors, and whether the paper says so."""
    doc = load(RESULTS / "reproduce_paper" / "outcomes.json")
    runs = {(r["scenario"], r["controller"]): r for r in doc["results"]}
    lines = ["| scenario | pid | mtte | proposed |", "|---|---|---|---|"]
    mark = {True: " ✓", False: " ✗", None: ""}
    for s in SCENARIOS:
        cells = []
        for c in CONTROLLERS:
            r = runs[(s, c)]
            cells.append((f"falls ({r['fall_time_s']:.2f} s)" if r["fell"] else
                          f"upright ({r['max_abs_pitch_deg']:.1f}°)") + mark[r["agrees_with_paper"]])
        lines.append(f"| {s} | {' | '.join(cells)} |")
    judged = [r["agrees_with_paper"] for r in doc["results"] if r["agrees_with_paper"] is not None]
    lines += ["", f"✓ / ✗: the same / the opposite fall outcome as the paper reports "
              f"({sum(judged)} of {len(judged)} cells with a fall verdict agree); max |θ| in "
              "brackets."]
    return "\n".join(lines)


def wilson_cell(summary: dict, bold: bool = False) -> str:
    """A Monte-Carlo controller summary (thousands of samples): "0.915 [0.901, 0.926]"."""
    return interval_text(summary["survival_rate"], summary["survival_wilson95"], 3, bold)


def task_wilson_cell(summary: dict, bold: bool = False) -> str:
    """A Monte-Carlo controller summary's task outcome: "0.880 [0.865, 0.894]"."""
    return interval_text(summary["task_rate"], summary["task_wilson95"], 3, bold)


def render_paper_ice(_: str = "") -> str:
    """Survival on the paper's ice under uncertainty, one row per scenario profile."""
    lines = ["| scenario | samples | outcome | pid | mtte | proposed |", "|---|---|---|---|---|---|"]
    for scenario in ("acceleration", "deceleration"):
        doc = load(RESULTS / "monte_carlo_paper_ice" / scenario / "summary.json")
        ctrl = doc["controllers"]
        best = max(ctrl[c]["task_rate"] for c in CONTROLLERS)
        cells = [task_wilson_cell(ctrl[c], bold=ctrl[c]["task_rate"] == best) for c in CONTROLLERS]
        lines.append(f"| {doc['config']['scenario']} | {grouped(doc['samples'])} | task done | "
                     f"{' | '.join(cells)} |")
        cells = [wilson_cell(ctrl[c]) for c in CONTROLLERS]
        lines.append(f"| | | survival | {' | '.join(cells)} |")
    lines += ["", "The task outcome (upright, drove and tracked) and survival, each with its "
              "Wilson 95 % interval; bold: the best task rate."]
    return "\n".join(lines)


def render_mc_summary(study: str) -> str:
    """A Monte-Carlo ``summary.json``'s per-controller table (survival, quantiles) and its run."""
    if study not in STUDY_FILES:
        raise ValueError(f"unknown study {study!r}; known: {sorted(STUDY_FILES)}")
    doc = load(RESULTS / STUDY_FILES[study][0])
    cfg = doc["config"]
    lines = [f"{grouped(doc['samples'])} samples ({grouped(doc['simulated_samples'])} simulated), "
             f"scenario `{cfg['scenario']}`, {cfg['plant']} plant, {cfg['dtype']}, "
             f"{cfg['duration_s']:g} s, seed {cfg['seed']}; {sci(doc['env_steps_per_s'])} env-steps/s "
             f"in {doc['wall_time_s']:.0f} s on {machine_of(doc)} (chunks of "
             f"{grouped(doc['chunk_size'])}, peak host memory {doc['peak_host_rss_mb']:.0f} MB).", "",
             "| controller | task done [Wilson 95 %] | survival [Wilson 95 %] | "
             "max \\|θ\\| q50 / q95 (deg) | max slip q95 (m/s) | tracking RMS q50 (m/s) | "
             "\\|final speed error\\| q95 (m/s) | diverged |",
             "|---|---|---|---|---|---|---|---|"]
    best = max(v["task_rate"] for v in doc["controllers"].values())
    for name, c in doc["controllers"].items():
        pitch = c["max_abs_pitch_deg"]
        lines.append(f"| {name} | {task_wilson_cell(c, c['task_rate'] == best)} | {wilson_cell(c)} | "
                     f"{pitch['q50']:.2f} / {pitch['q95']:.1f} | {c['max_slip_mps']['q95']:.2f} | "
                     f"{c['tracking_rms_mps']['q50']:.3f} | "
                     f"{c['abs_final_speed_error_mps']['q95']:.3f} | {c['diverged']} |")
    return "\n".join(lines)


def render_readme_results(_: str = "") -> str:
    """The README's table of headline results, one row per study, each linked to its page."""
    out = load(RESULTS / "reproduce_paper" / "outcomes.json")
    real = {(c["scenario"], c["controller"]): c for c in out["realistic"]}
    runs = {(r["scenario"], r["controller"]): r for r in out["results"]}
    judged = [r["agrees_with_paper"] for r in out["results"] if r["agrees_with_paper"] is not None]
    mc = load(RESULTS / "monte_carlo" / "summary.json")
    surv = {c: mc["controllers"][c]["survival_rate"] for c in CONTROLLERS}
    task = {c: mc["controllers"][c]["task_rate"] for c in CONTROLLERS}
    ice = {s: load(RESULTS / "monte_carlo_paper_ice" / s / "summary.json")
           for s in ("acceleration", "deceleration")}
    tune = load(RESULTS / "tune" / "summary.json")
    held = tune["held_out"]
    tol = load(RESULTS / "sensor_tolerance" / "tolerance.json")
    cliff = tol["cliffs"]["encoder_cpr"]["mtte"]["interpolated"]
    lin = load(RESULTS / "linear_analysis" / "linear_analysis.json")
    stable = {tuple(r["signs"]): r["fraction_stable"] for r in lin["sign_patterns"]}
    only_negative = all(v == 0.0 for k, v in stable.items() if k != (-1, -1, -1, -1))
    rows = [
        ("Linear analysis (§2.2)", "docs/guide/linear.md",
         f"stable only with all four gains negative: {'yes' if only_negative else 'no'} "
         f"({lin['sign_pattern_samples']:,} magnitudes per sign pattern); "
         f"step-response undershoot {lin['velocity_undershoot_mps']:.3f} m/s".replace(",", " ")),
        ("Paper's four scenarios, ideal sensors (§4)", "docs/guide/reproduction.md",
         f"{sum(judged)} of {len(judged)} fall verdicts as the paper reports; pid falls on "
         f"acceleration ice at {runs[('acceleration', 'pid')]['fall_time_s']:.2f} s"),
        ("The same, realistic sensors",
         "docs/guide/reproduction.md#the-papers-matrix-under-realistic-sensors",
         "proposed does the task (survives) in " + ", ".join(
             f"{s} {real[(s, 'proposed')]['task_rate']:.3f} ({real[(s, 'proposed')]['survival']:.3f})"
             for s in SCENARIOS)),
        ("Sensor tolerance", "docs/guide/sensing.md#sensor-tolerance",
         f"encoder resolution decides mtte (cliff {cliff:,.0f} counts/rev)".replace(",", " ")),
        (f"Monte-Carlo, {grouped(mc['samples'])} random surfaces", "docs/guide/monte_carlo.md",
         "task done " + " / ".join(f"{c} {task[c]:.3f}" for c in CONTROLLERS)
         + "; survival " + " / ".join(f"{c} {surv[c]:.3f}" for c in CONTROLLERS)),
        ("The paper's ice under model and sensor uncertainty, task done (survival)",
         "docs/guide/reproduction.md#the-papers-ice-under-model-and-sensor-uncertainty",
         "; ".join(f"{s}: " + " / ".join(
             f"{c} {ice[s]['controllers'][c]['task_rate']:.3f} "
             f"({ice[s]['controllers'][c]['survival_rate']:.3f})" for c in CONTROLLERS)
             for s in ice)),
        ("Gradient tuning, held out", "docs/guide/tuning.md",
         f"survival: tuned {held['tuned']['survival_rate']:.3f} against the paper's "
         f"{held['paper']['survival_rate']:.3f} ({grouped(held['paper']['samples'])} surfaces)"
         + (f"; task done {held['tuned']['task_rate']:.3f} against "
            f"{held['paper']['task_rate']:.3f}" if "task_rate" in held["paper"] else
            "; task outcome not measured")),
    ]
    lines = ["| study | result | page |", "|---|---|---|"]
    for name, page, result in rows:
        lines.append(f"| {name} | {result} | [{page.split('/')[-1].split('#')[0]}]({page}) |")
    return "\n".join(lines)


# --- benchmarks -------------------------------------------------------------------------------

BENCHMARK_FILES = {
    "cpu": ("benchmark_cpu.json", "benchmark_cpu_unroll4.json"),
    "gpu": ("benchmark_gpu.json", "benchmark_gpu_unroll16.json"),
}
"""The committed ``benchmark.py`` outputs, per device family (the plain run, then the unrolled)."""


def bench_docs(family: str) -> list[tuple[str, dict]]:
    """``(file name, document)`` of the committed benchmark runs of ``family`` that exist."""
    return [(name, load(BENCHMARKS / name)) for name in BENCHMARK_FILES[family]
            if (BENCHMARKS / name).exists()]


def render_bench_runs(family: str) -> str:
    """Where each benchmark run of ``family`` was measured (or "not measured")."""
    docs = bench_docs(family)
    if not docs:
        return f"{family.upper()}: not measured."
    lines = ["| file | device | date (UTC) | commit | load (1 min) | command |", "|---|---|---|---|---|---|"]
    for name, doc in docs:
        commit, date, mach, command = provenance_cells(doc)
        load1 = (doc.get("provenance", {}).get("load_average_1_5_15") or [None])[0]
        lines.append(f"| `benchmarks/{name}` | {mach} | {date} | {commit} | "
                     f"{fixed(load1, 1)} | {command} |")
    return "\n".join(lines)


def render_bench_closed_loop(family: str) -> str:
    """Closed-loop throughput rows of ``family``'s runs (every plant, batch and unroll)."""
    docs = bench_docs(family)
    if not docs:
        return "not measured"
    lines = ["| device | closed loop | batch | unroll | env-steps/s | compile + first (s) | "
             "flops / env-step | bytes / env-step |", "|---|---|---|---|---|---|---|---|"]
    label = {"longitudinal": "analytic longitudinal", "full": "analytic full", "mjx": "MJX"}
    for _, doc in docs:
        mach = machine_of(doc)
        for key in ("analytic_longitudinal", "analytic_full", "mjx"):
            rows = doc.get(key)
            if not isinstance(rows, list):
                continue
            best = max((r["env_steps_per_s"] for r in rows), default=None)
            for r in rows:
                rate = sci(r["env_steps_per_s"])
                if r["env_steps_per_s"] == best:
                    rate = f"**{rate}**"
                flops = r.get("flops_per_env_step")
                nbytes = r.get("bytes_per_env_step")
                lines.append(f"| {mach} | {label[r['plant']]} | {grouped(r['batch'])} | {r['unroll']} | "
                             f"{rate} | {fixed(r['compile_and_first_s'], 1)} | "
                             f"{grouped(round(flops)) if flops else '–'} | "
                             f"{grouped(round(nbytes)) if nbytes else '–'} |")
    return "\n".join(lines)


def render_bench_gradient(family: str) -> str:
    """Gradient cost rows (``value_and_grad`` time over forward time) of ``family``'s runs."""
    docs = [d for d in bench_docs(family) if d[0] == BENCHMARK_FILES[family][0]]
    if not docs:
        return "not measured"
    lines = ["| device | plant | batch | remat | forward env-steps/s | value_and_grad env-steps/s | "
             "gradient / forward time |", "|---|---|---|---|---|---|---|"]
    n = 0
    for _, doc in docs:
        mach = machine_of(doc)
        for g in (doc.get("gradient_batches") or []) + (doc.get("gradient_full") or []):
            n += 1
            remat = "yes" if g["remat"] else "no"
            lines.append(f"| {mach} | {g['plant']} | {grouped(g['batch'])} | {remat} | "
                         f"{sci(g['forward_env_steps_per_s'])} | {sci(g['grad_env_steps_per_s'])} | "
                         f"{g['grad_over_forward_time']:.2f}× |")
    return "\n".join(lines) if n else "not measured"


def render_bench_other(family: str) -> str:
    """Native MuJoCo, controller latency, tuning cost and the ratios of ``family``'s plain run."""
    docs = [d for d in bench_docs(family) if d[0] == BENCHMARK_FILES[family][0]]
    if not docs:
        return "not measured"
    _, doc = docs[0]
    native = doc.get("native_mujoco", {})
    lat = doc.get("frozen_latency", {})
    ratios = doc.get("ratios", {})
    tun = doc.get("tuning_to_fixed_loss")
    lines = [f"Measured on {machine_of(doc)}.", "", "| figure | value |", "|---|---|"]
    if "mj_step_steps_per_s" in native:
        lines.append(f"| native MuJoCo `mj_step` alone, 1 env | "
                     f"{sci(native['mj_step_steps_per_s'])} steps/s |")
        lines.append(f"| native MuJoCo + `FrozenController` in the loop (1 kHz) | "
                     f"{sci(native['with_frozen_controller_steps_per_s'])} steps/s |")
    else:
        lines.append(f"| native MuJoCo | not measured ({native.get('skipped', 'absent')}) |")
    if lat.get("python_us_per_step") is not None:
        lines.append(f"| `FrozenController.step` (CPython) | {lat['python_us_per_step']:.1f} µs |")
    lines.append("| C `twip_step` | " + (f"{lat['c_ns_per_step']:.0f} ns |" if lat.get("c_ns_per_step")
                                          else "not measured (no C compiler) |"))
    if isinstance(tun, dict) and "gradient" in tun:
        for key, name in (("gradient", "gradient (smooth loss, Adam)"), ("cma_es", "CMA-ES (exact loss)")):
            at = tun[key]["at"]
            lines.append(f"| tuning to {tun['target_fraction_of_paper_loss']:g} × the paper's loss, {name} | "
                         + (f"{sci(at['env_steps'])} env-steps, {at['wall_s']:.1f} s |" if at
                            else "not reached |"))
    names = {"analytic_longitudinal_over_mjx": "analytic longitudinal / MJX",
             "analytic_full_over_mjx": "analytic full / MJX",
             "analytic_longitudinal_over_full": "analytic longitudinal / analytic full",
             "analytic_longitudinal_over_native_mujoco": "analytic longitudinal / native MuJoCo",
             "grad_over_forward_time_per_env_step": "gradient / forward time (longitudinal, first batch)",
             "python_over_c_latency": "Python / C controller latency"}
    for key, name in names.items():
        v = ratios.get(key)
        if v is not None:
            lines.append(f"| ratio: {name} | {v:.3g} |")
    return "\n".join(lines)


def render_bench_latency(family: str) -> str:
    """The control step's latency distribution and allocation check of ``family``'s plain run."""
    docs = [d for d in bench_docs(family) if d[0] == BENCHMARK_FILES[family][0]]
    if not docs or "step_latency" not in docs[0][1]:
        return "not measured"
    doc = docs[0][1]
    lat = doc["step_latency"]
    us = lambda ns: f"{ns / 1000:.2f} µs" if ns >= 1000 else f"{ns:.0f} ns"  # noqa: E731
    lines = [f"Measured on {machine_of(doc)}; inputs: {lat['inputs']}.", "",
             "| runtime | calls | median | p99 | p99.99 | max |", "|---|---|---|---|---|---|"]
    rows = [("`FrozenController.step` (CPython)", lat["python"])]
    rows += [(f"C `twip_step`, `TWIP_REAL` {real}", r) for real, r in lat.get("c", {}).items()]
    for name, r in rows:
        lines.append(f"| {name} | {grouped(r['calls'])} | {us(r['median_ns'])} | {us(r['p99_ns'])} | "
                     f"{us(r['p99_99_ns'])} | {us(r['max_ns'])} |")
    for real, r in lat.get("c", {}).items():
        chk = r["allocation_check"]
        lines += ["", f"C {real}: the timer pair alone costs {r['timer_pair_median_ns']} ns (median, "
                  f"included above); the step's object file calls "
                  f"{', '.join(f'`{u}`' for u in chk['undefined_symbols']) or 'nothing'} "
                  f"({'no allocator' if not chk['allocators_called'] else chk['allocators_called']}); "
                  f"its stack frame is {chk['step_stack_bytes']} bytes."]
    return "\n".join(lines)


def render_mc_scaling(family: str) -> str:
    """The Monte-Carlo's layouts over processes and host devices (``mc_scaling.py``)."""
    path = BENCHMARKS / f"mc_scaling_{family}.json"
    if not path.exists():
        return "not measured"
    doc = load(path)
    cfg = doc["config"]
    commit, date, mach, command = provenance_cells(doc)
    load1 = (doc.get("provenance", {}).get("load_average_1_5_15") or [None])[0]
    lines = [f"`benchmarks/{path.name}`: {mach}, {date}, commit {commit}, load {fixed(load1, 1)} at "
             f"the start; command {command}. {grouped(cfg['samples'])} samples × "
             f"{cfg['controllers']} controllers × {cfg['duration_s']:g} s = "
             f"{cfg['env_steps'] / 1e6:.1f} M env-steps per run; medians of {cfg['repeats']} "
             "interleaved runs after a warm-up.", "",
             "| layout | wall time | env-steps/s | every run (s) |", "|---|---|---|---|"]
    for r in doc["rows"]:
        each = ", ".join(f"{x['wall_s']:.1f}" for x in r["runs"])
        lines.append(f"| {r['layout']} | {r['median_wall_s']:.1f} s | "
                     f"{sci(r['median_env_steps_per_s'])} | {each} |")
    return "\n".join(lines)


TUNING_FILES = {"cpu": "tuning_cpu.json", "gpu": "tuning_gpu.json"}
"""The committed ``tuning_benchmark.py`` outputs, per device family."""


def render_tuning(family: str) -> str:
    """The tuning benchmark's medians over seeds (``tuning_benchmark.py``'s table) and checks."""
    path = BENCHMARKS / TUNING_FILES[family]
    if not path.exists():
        return f"{family.upper()}: not measured."
    doc = load(path)
    commit, date, mach, command = provenance_cells(doc)
    cfg = doc["config"]
    if cfg.get("budget_env_steps") is not None:
        budget = (f"a budget of {sci(cfg['budget_env_steps'])} env-steps per run (wall cap "
                  f"{cfg['budget_s']:g} s), windows of {cfg['window']} periods, tune_recipe's "
                  f"batch {cfg['recipe_batch']}")
        pop = ("ES population " + (str(cfg["popsize"]) if cfg["popsize"] else
                                   "4 + ⌊3 ln n⌋ rounded up to a multiple of the rows"))
    else:
        budget = f"{cfg['budget_s']:g} s of wall time per run"
        pop = f"ES population {cfg['popsize']}"
    lines = [f"`benchmarks/{path.name}`: {mach}, {date}, commit {commit}; command {command}. "
             f"{cfg['plant']} plant, {cfg['horizon_periods']}-period rollouts, {cfg['rows']} rows of "
             f"{cfg['batch']} examples per call, {pop}, "
             f"{cfg['heldout_examples']} held-out examples, {budget}.",
             "",
             f"Paper controller: held-out exact loss {doc['paper_heldout_exact_loss']:.6f} "
             f"(survival {doc['paper_heldout_survival']:.3f}); target {doc['target_loss']:.6f}.",
             "",
             "| n | method | family | reached | env-steps to target | wall to target (s) | "
             "held-out loss at budget | survival at budget |", "|---|---|---|---|---|---|---|---|"]
    for g in doc["groups"]:
        env = g["median_env_steps_to_target"]
        wall = g["median_wall_s_to_target"]
        lines.append(f"| {g['n_params']} | {g['method']} | {g['family']} | {g['reached']}/{g['seeds']} | "
                     f"{'not reached' if env is None else sci(env)} | "
                     f"{'not reached' if wall is None else f'{wall:.2f}'} | "
                     f"{g['median_heldout_exact_loss']:.4g} | {g['median_heldout_survival']:.3f} |")
    lines += ["", "| n | best gradient method at budget | best ES at budget | gradient no worse at budget |",
              "|---|---|---|---|"]
    for n, c in doc["checks"].items():
        gm, gl = c["best_gradient_loss_at_budget"]
        em, el = c["best_es_loss_at_budget"]
        no_worse = "yes" if c["gradient_no_worse_at_budget"] else "no"
        lines.append(f"| {n} | {gm} {gl:.4g} | {em} {el:.4g} | {no_worse} |")
    lines += ["", "| n | best gradient to target (env-steps, wall) | best ES to target (env-steps, "
              "wall) | ES / gradient env-steps | ES / gradient wall |", "|---|---|---|---|---|"]

    def to_target(best_env, best_wall):
        if best_env is None:
            return "none reached"
        return f"{best_env[0]} {sci(best_env[1])}, {best_wall[0]} {best_wall[1]:.1f} s"

    def ratio(v):
        return "n/a" if v is None else f"{v:.2f}"

    for n, c in doc["checks"].items():
        lines.append(f"| {n} | {to_target(c['best_gradient_by_env_steps'], c['best_gradient_by_wall'])}"
                     f" | {to_target(c['best_es_by_env_steps'], c['best_es_by_wall'])} | "
                     f"{ratio(c['env_steps_ratio_es_over_gradient'])} | "
                     f"{ratio(c['wall_ratio_es_over_gradient'])} |")
    return "\n".join(lines)


def render_tuning_long(family: str) -> str:
    """The ES baselines run 10x longer at the largest size (``tuning_<family>_es_long.json``)
    against the main file's target and its best gradient method there."""
    main_path = BENCHMARKS / TUNING_FILES[family]
    path = BENCHMARKS / f"tuning_{family}_es_long.json"
    if not (path.exists() and main_path.exists()):
        return f"{family.upper()}: not measured."
    main, doc = load(main_path), load(path)
    commit, date, mach, command = provenance_cells(doc)
    target = main["target_loss"]
    n = max(r["n_params"] for r in doc["curves"])
    grad = main["checks"][str(n)]
    lines = [f"`benchmarks/{path.name}`: {mach}, {date}, commit {commit}; command {command}. "
             f"n = {n}, a budget of {sci(doc['config']['budget_env_steps'])} env-steps per run; "
             f"held-out loss against `{main_path.name}`'s target {target:.6f}.", "",
             "| method | reached | median env-steps to target | median wall to target (s) | "
             "median best held-out loss | env-steps ratio to the best gradient | wall ratio |",
             "|---|---|---|---|---|---|---|"]
    g_env = grad["best_gradient_by_env_steps"]
    g_wall = grad["best_gradient_by_wall"]
    for m in sorted({c["method"] for c in doc["curves"]}):
        curves = [c["curve"] for c in doc["curves"] if c["method"] == m]
        hits = [next((p for p in c if p["heldout_exact_loss"] <= target), None) for c in curves]
        env = float(np.median([h["env_steps"] if h else np.inf for h in hits]))
        wall = float(np.median([h["wall_s"] if h else np.inf for h in hits]))
        best = float(np.median([min(p["heldout_exact_loss"] for p in c) for c in curves]))
        reached = sum(h is not None for h in hits)
        if np.isfinite(env):
            env_s, wall_s = sci(env), f"{wall:.1f}"
            r_env = f"{env / g_env[1]:.1f}" if g_env else "n/a"
            r_wall = f"{wall / g_wall[1]:.1f}" if g_wall else "n/a"
        else:
            budget = doc["config"]["budget_env_steps"]
            run_wall = float(np.median([c[-1]["wall_s"] for c in curves]))
            env_s = f"not reached in {sci(budget)}"
            wall_s = f"not reached in {run_wall:.0f}"
            r_env = f"> {budget / g_env[1]:.1f}" if g_env else "n/a"
            r_wall = f"> {run_wall / g_wall[1]:.1f}" if g_wall else "n/a"
        lines.append(f"| {m} | {reached}/{len(curves)} | {env_s} | {wall_s} | {best:.4g} | "
                     f"{r_env} | {r_wall} |")
    if g_env:
        lines += ["", f"Best gradient method at n = {n} in `{main_path.name}`: {g_env[0]}, median "
                  f"{sci(g_env[1])} env-steps to the target; fastest by wall time: {g_wall[0]}, "
                  f"{g_wall[1]:.1f} s."]
    return "\n".join(lines)


def render_gradient_diagnostic(_: str = "") -> str:
    """``gradient_diagnostic.py``'s variance and bias table and its reference split."""
    path = RESULTS / "gradient_diagnostic" / "gradient_diagnostic.json"
    if not path.exists():
        return "not measured"
    doc = load(path)
    commit, date, mach, command = provenance_cells(doc)
    cfg = doc["config"]
    lines = [f"`experiments/results/gradient_diagnostic/gradient_diagnostic.json`: {mach}, {date}, "
             f"commit {commit}; command {command}. {cfg['plant']} plant, n = {cfg['n_params']}, "
             f"{cfg['examples']} examples per estimator, reference {cfg['reference_pairs']} "
             f"antithetic pairs, σ = {cfg['sigma']:g}.", "",
             "| H | reference norm | its standard error | pairs with one side fallen | their share "
             "| the rest |", "|---|---|---|---|---|---|"]
    for r in doc["reference"]:
        lines.append(f"| {r['horizon']} | {r['norm']:.3g} | {r['se']:.2g} | "
                     f"{r['fall_jump_pairs']}/{r['pairs']} | {r['norm_fall_jumps']:.3g} | "
                     f"{r['norm_without_fall_jumps']:.3g} ± {r['se_without_fall_jumps']:.2g} |")
    lines += ["", "| H | estimator | variance | bias / norm | cosine | bias / norm, no fall jumps "
              "| cosine, no fall jumps | (bias² + var/8) |", "|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        lines.append(f"| {r['horizon']} | {r['estimator']} | {r['variance']:.2g} | "
                     f"{r['relative_bias']:.2f} | {r['cosine_to_reference']:+.2f} | "
                     f"{r['relative_bias_without_fall_jumps']:.2f} | "
                     f"{r['cosine_without_fall_jumps']:+.2f} | {r['mse_batch8']:.2g} |")
    return "\n".join(lines)


def render_controller_comparison(_: str = "") -> str:
    """The user laws against the paper's three (``compare_controllers.py``'s comparison.json)."""
    path = RESULTS / "controllers" / "comparison.json"
    if not path.exists():
        return "not measured"
    doc = load(path)
    commit, date, mach, command = provenance_cells(doc)
    rows = doc["scenarios"]
    names = doc["controllers"]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    trials = next((r["realistic"]["trials"] for r in rows if "realistic" in r), None)
    lines = [f"`experiments/results/controllers/comparison.json`: {mach}, {date}, commit {commit}; "
             f"command {command}. Each cell: the ideal-sensor outcome (upright or fell, largest "
             f"|θ|, task done or not), then of {trials} realistic-sensor trials the ones that did "
             "the task and the survivors.", "",
             "| controller | " + " | ".join(scenarios) + " |",
             "|---|" + "---|" * len(scenarios)]
    for n in names:
        cells = []
        for s in scenarios:
            r = next(x for x in rows if x["controller"] == n and x["scenario"] == s)
            ideal = "fell" if r["ideal"]["fell"] else "upright"
            task = "task done" if r["ideal"]["task_done"] else "**no task**"
            real = r.get("realistic")
            tail = (f"; task {real['task_done']}/{real['trials']}, survived "
                    f"{real['survived']}/{real['trials']}" if real else "")
            cells.append(f"{ideal} ({r['ideal']['max_abs_pitch_deg']:.1f}°), {task}{tail}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    studies = doc["studies"]
    mc = studies["monte_carlo_paper_ice"]
    lines += ["", "Monte-Carlo on the paper's ice (task done / survival, each with its Wilson "
              "95 % interval):", "",
              "| controller | " + " | ".join(mc) + " |", "|---|" + "---|" * len(mc)]
    for n in names:
        cells = []
        for entry in mc.values():
            if entry["status"] != "measured" or n not in entry["survival"]:
                cells.append("not run")
                continue
            lo, hi = entry["survival_ci95"][n] or (None, None)
            rate = (entry.get("task_rate") or {}).get(n)
            tlo, thi = (entry.get("task_ci95") or {}).get(n) or (None, None)
            task = ("task not measured" if rate is None
                    else f"{rate:.3f} [{fixed(tlo, 3)}, {fixed(thi, 3)}]")
            cells.append(f"{task} / {entry['survival'][n]:.3f} [{fixed(lo, 3)}, {fixed(hi, 3)}]")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    tol = studies["sensor_tolerance"]
    if tol["status"] == "measured" and tol.get("cliffs"):
        channels = list(tol["cliffs"])
        task_cliffs = tol.get("task_cliffs") or {}
        lines += ["", "Sensor-tolerance cliffs: the first level, from the mildest, at which the "
                  "task outcome / survival drops below 0.5 (the mildest level itself, e.g. 0 "
                  "noise or 262 144 counts/rev, when the law fails even there; none when it "
                  "never does on the grid):", "",
                  "| controller | " + " | ".join(channels) + " |",
                  "|---|" + "---|" * len(channels)]

        def level(c):
            if c is None:
                return "not run"
            lvl = c.get("first_failing_level")
            return "none" if lvl is None else f"{lvl:g}"

        for n in names:
            cells = []
            for ch in channels:
                c = tol["cliffs"][ch].get(n)
                if c is None:
                    cells.append("not run")
                    continue
                task = level(task_cliffs[ch].get(n)) if ch in task_cliffs else "not measured"
                cells.append(f"{task} / {level(c)}")
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    else:
        lines += ["", f"Sensor-tolerance cliffs: not run (`{tol['command']}`)."]
    lines += ["", "Tuning runs: exact loss (task done, survival) on held-out surfaces (lower "
              "loss is better); the CMA-ES baseline had the same simulation budget:", "",
              "| law | steps × batch | initial | tuned | CMA-ES best | paper's proposed | "
              "held-out surfaces |", "|---|---|---|---|---|---|---|"]
    for n, entry in studies["tuning"].items():
        if entry["status"] != "measured":
            lines.append(f"| {n} | not run (`{entry['command']}`) | | | | | |")
            continue
        h = entry["held_out"]
        cells = [f"{h[k]['loss']:.5f} ({fixed(h[k].get('task_rate'), 3)}, "
                 f"{h[k]['survival']:.3f})"
                 for k in ("initial", "tuned", "cma_es_best", "paper_proposed")]
        lines.append(f"| {n} | {entry['steps']} × {entry['batch']} | " + " | ".join(cells)
                     + f" | {entry['held_out_samples']} |")
    return "\n".join(lines)


TOLERANCE_FILES = {"sensor_tolerance": "sensor_tolerance/tolerance.json",
                   "sensor_tolerance_controllers": "sensor_tolerance_controllers/tolerance.json"}


def render_tolerance_task(study: str) -> str:
    """A sensor-tolerance study's task outcome: the cliffs where the task fails before survival
    does (the law stays up but stops driving or tracking), and the task at the target sensors."""
    if study not in TOLERANCE_FILES:
        raise ValueError(f"unknown tolerance study {study!r}; known: {sorted(TOLERANCE_FILES)}")
    doc = load(RESULTS / TOLERANCE_FILES[study])
    if "task_cliffs" not in doc:
        return "Task outcome: not measured in this file."
    names = [n for n in doc["controllers"] if "/" not in n]
    lines = ["| controller | channel | task cliff | survival cliff |", "|---|---|---|---|"]
    differ = 0
    for channel, per in doc["task_cliffs"].items():
        for n in names:
            task, surv = per[n]["interpolated"], doc["cliffs"][channel][n]["interpolated"]
            if task != surv:
                differ += 1
                lines.append(f"| {n} | {channel} | {'none' if task is None else f'{task:.3g}'} | "
                             f"{'none' if surv is None else f'{surv:.3g}'} |")
    if not differ:
        lines = ["Every task cliff equals its survival cliff."]
    else:
        lines = [f"Where the task fails before survival does ({differ} of "
                 f"{len(names) * len(doc['task_cliffs'])} law–channel pairs; everywhere else the "
                 "two cliffs are equal), levels interpolated where the pooled rate crosses 0.5:",
                 ""] + lines
    target = doc["target"]
    sensors = target["sensors"]
    lines += ["", f"At the robot-ready target sensors (pitch noise "
              f"{1e3 * sensors['pitch_noise']:g} mrad, gyro noise {sensors['gyro_noise']:g} rad/s, "
              f"{sensors['counts_per_rev']:g}-count encoders), task done / survival per profile, "
              "Wilson 95 %:", "",
              "| controller | " + " | ".join(doc["profiles"]) + " |",
              "|---|" + "---|" * len(doc["profiles"])]
    for n in names:
        cells = []
        for p in doc["profiles"]:
            t = target["survival"][n][p]
            cells.append(f"{interval_text(t['task'], t['task_wilson95'], 3)} / "
                         f"{t['survival']:.3f}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


RENDERERS = {
    "tolerance_task": render_tolerance_task,
    "provenance": render_provenance,
    "realistic_matrix": render_realistic_matrix,
    "paper_outcomes": render_paper_outcomes,
    "attitude_gate": render_attitude_gate,
    "readme_results": render_readme_results,
    "paper_ice": render_paper_ice,
    "mc_summary": render_mc_summary,
    "bench_runs": render_bench_runs,
    "bench_closed_loop": render_bench_closed_loop,
    "bench_gradient": render_bench_gradient,
    "bench_other": render_bench_other,
    "bench_latency": render_bench_latency,
    "tuning": render_tuning,
    "mc_scaling": render_mc_scaling,
    "controller_comparison": render_controller_comparison,
    "gradient_diagnostic": render_gradient_diagnostic,
    "tuning_long": render_tuning_long,
}
"""Renderer of each block kind; a block ``kind:argument`` calls ``RENDERERS[kind](argument)``."""


def render_block(name: str) -> str:
    """The body of the generated block ``name`` (``ValueError`` for an unknown kind)."""
    kind, _, arg = name.partition(":")
    if kind not in RENDERERS:
        raise ValueError(f"unknown generated block {name!r}; known kinds: {sorted(RENDERERS)}")
    return RENDERERS[kind](arg).rstrip("\n") + "\n"


def render_text(text: str) -> str:
    """``text`` with every generated block re-rendered."""
    return BLOCK.sub(lambda m: m.group(1) + render_block(m.group("name")) + m.group(4), text)


def pages() -> list[Path]:
    """Every page that may hold generated blocks: the README and the docs."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="report stale blocks, change nothing")
    args = ap.parse_args(argv)
    stale = []
    for page in pages():
        text = page.read_text()
        new = render_text(text)
        if new == text:
            continue
        names = [m.group("name") for m, n in zip(BLOCK.finditer(text), BLOCK.finditer(new))
                 if m.group("body") != n.group("body")]
        stale += [f"{page.relative_to(ROOT)}: {n}" for n in names]
        if not args.check:
            page.write_text(new)
    if stale:
        print(("stale generated blocks (run python experiments/render_docs.py):\n  " if args.check
               else "re-rendered:\n  ") + "\n  ".join(stale))
    return 1 if (stale and args.check) else 0


if __name__ == "__main__":
    sys.exit(main())
