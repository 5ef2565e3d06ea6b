"""The worked user controllers against the paper's three, through every study.

    python experiments/compare_controllers.py [--out DIR] [--trials N] [--residual FROZEN.json]
        [--quick]

Runs the paper's four scenarios of §4 (full plant) for pid, mtte, proposed (the paper's law
through the :class:`~twipjax.control.interface.Controller` interface), ``lqr_traction``
(:mod:`twipjax.control.lqr`) and the residual of :mod:`twipjax.control.residual`:
``residual_tuned``, read from ``--residual`` (a frozen file; by default the committed tuning run's,
when it exists), else ``residual_mlp``, the untrained residual, which is the paper's law
exactly: with ideal sensors (outcomes in the paper's units) and under
``realistic_sensors()``, ``--trials`` seeded realisations a cell (trial j: ``fold_in(PRNGKey(0),
j)``, common random numbers across controllers). It then collects the studies that run the same
laws through their own scripts (the commands are in ``COMMANDS`` and in ``DIR/comparison.json``):
the Monte-Carlo on the paper's ice, the sensor-tolerance cliffs and the tuning runs. A study whose
result file is absent is reported as ``not run``, never filled in. Writes ``DIR/comparison.json``
(atomic, with provenance) and ``DIR/comparison.png``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import provenance, repo_relative  # noqa: E402

from twipjax.control.controller import MODES, paper_controller, paper_law  # noqa: E402
from twipjax.control.interface import stack_params  # noqa: E402
from twipjax.control.lqr import LQR_TRACTION  # noqa: E402
from twipjax.control.residual import RESIDUAL  # noqa: E402
from twipjax.dynamics.params import paper_robot  # noqa: E402
from twipjax.dynamics.sensors import realistic_sensors  # noqa: E402
from twipjax.jsonio import atomic_write_json, read_json  # noqa: E402
from twipjax.optimize import reproduce  # noqa: E402
from twipjax.optimize.monte_carlo import wilson_interval  # noqa: E402
from twipjax.scenarios import SCENARIOS, paper_scenario, stack  # noqa: E402

RESULTS = Path(__file__).parent / "results"
SCHEMA = "twipjax.controller_comparison"
PAPER = tuple(MODES)
USER = ("lqr_traction", "residual_mlp", "residual_tuned")
DEFAULT_TRIALS = 32

# The studies of the other scripts, run on the same laws: (result file, command).
LAWS = ("--controller twipjax.control.lqr:LQR_TRACTION "
        "--controller tuned_laws:tuned_residual")
COMMANDS = {
    "monte_carlo_paper_ice": {
        p: (f"monte_carlo_controllers/{p}/summary.json",
            f"python experiments/monte_carlo.py --samples 2000 --scenario {p} --seed 3 "
            f"--out experiments/results/monte_carlo_controllers/{p} --set 'ice_mu_s=[0.2,0.2]' "
            f"--set 'ice_mu_k_ratio=[0.5,0.5]' --set 'patch_start=[0.5,1.5]' --no-figures "
            f"{LAWS}")
        for p in ("acceleration", "deceleration")},
    "sensor_tolerance": ("sensor_tolerance_controllers/tolerance.json",
                         "XLA_FLAGS=--xla_force_host_platform_device_count=2 "
                         "python experiments/sensor_tolerance.py --trials 16 "
                         f"--out experiments/results/sensor_tolerance_controllers {LAWS}"),
    "tuning": {
        "lqr_traction": ("tune_lqr/summary.json",
                         "python experiments/tune.py --out experiments/results/tune_lqr "
                         "--controller twipjax.control.lqr:LQR_TRACTION"),
        "residual_tuned": ("tune_residual/summary.json",
                         "python experiments/tune.py --out experiments/results/tune_residual "
                         "--controller twipjax.control.residual:RESIDUAL"),
    },
}


def laws(residual_file: str | None):
    """``{name: Controller}``: the paper's three, the LQR and the residual."""
    robot = paper_robot()
    out = {m: paper_law(paper_controller(m, model=robot)) for m in PAPER}
    out["lqr_traction"] = LQR_TRACTION
    if residual_file is None:
        out["residual_mlp"] = RESIDUAL
    else:
        from tuned_laws import tuned_residual

        out["residual_tuned"] = tuned_residual(residual_file)
    return out


def scenario_rows(controllers: dict, trials: int, quick: bool):
    """Ideal-sensor outcomes and realistic-sensor survival of every (scenario, controller)."""
    robot = paper_robot()
    duration = 2.0 if quick else None
    cells = stack([paper_scenario(s, robot, **({"duration": duration} if duration else {}))[0]
                   for s in SCENARIOS])
    rows = []
    for name, law in controllers.items():
        ctrl = stack_params(law, [law.params] * len(SCENARIOS))
        ideal = jax.jit(lambda d, c: reproduce.grid_outcomes(robot, d, c))(cells, ctrl)
        if trials:
            summary = jax.jit(lambda d, c: reproduce.simulate_grid_trials(
                robot, d, c, trials, realistic_sensors(), 0))(cells, ctrl)
            upright = ~np.asarray(summary.fell) & ~np.asarray(summary.diverged)
            survived = upright.sum(axis=1)
            done = (upright & np.asarray(summary.task_done)).sum(axis=1)
        for i, scenario in enumerate(SCENARIOS):
            row = {"scenario": scenario, "controller": name,
                   "ideal": {k: (bool(np.asarray(v)[i]) if k in ("fell", "task_done")
                                 else float(np.asarray(v)[i]))
                             for k, v in ideal._asdict().items()}}
            if trials:
                k, j = int(survived[i]), int(done[i])
                row["realistic"] = {"trials": trials, "survived": k, "survival": k / trials,
                                    "survival_ci95": list(wilson_interval(k, trials)),
                                    "task_done": j, "task_rate": j / trials,
                                    "task_ci95": list(wilson_interval(j, trials))}
            rows.append(row)
    return rows


def collect(results: Path) -> dict:
    """The other scripts' results on the same laws, or ``not run`` with the command."""

    def entry(path, command, pick):
        file = results / path
        if not file.exists():
            return {"status": "not run", "command": command}
        doc = read_json(file)
        return {"status": "measured", "file": path, "command": command, **pick(doc)}

    def mc_pick(doc):
        return {"survival": {n: s["survival_rate"] for n, s in doc["controllers"].items()},
                "survival_ci95": {n: s["survival_wilson95"] for n, s in doc["controllers"].items()},
                "task_rate": {n: s.get("task_rate") for n, s in doc["controllers"].items()},
                "task_ci95": {n: s.get("task_wilson95") for n, s in doc["controllers"].items()},
                "samples": doc.get("samples"),
                "provenance": doc.get("provenance")}

    def tol_pick(doc):
        return {"cliffs": doc.get("cliffs"), "task_cliffs": doc.get("task_cliffs"),
                "provenance": doc.get("provenance")}

    def tune_pick(doc):
        held, loss = doc["held_out"], doc["held_out_exact_loss"]
        return {"held_out": {k: {"loss": loss[k], "survival": held[k]["survival_rate"],
                                 "survival_ci95": held[k]["survival_wilson95"],
                                 "task_rate": held[k].get("task_rate"),
                                 "task_ci95": held[k].get("task_wilson95")} for k in loss},
                "held_out_samples": doc["held_out_distribution"]["samples"],
                "steps": doc["config"].get("steps"), "batch": doc["config"].get("batch"),
                "training_wall_time_s": doc.get("training_wall_time_s"),
                "provenance": doc.get("provenance")}

    out = {"monte_carlo_paper_ice": {p: entry(*c, mc_pick)
                                     for p, c in COMMANDS["monte_carlo_paper_ice"].items()},
           "sensor_tolerance": entry(*COMMANDS["sensor_tolerance"], tol_pick),
           "tuning": {n: entry(*c, tune_pick) for n, c in COMMANDS["tuning"].items()}}
    return out


def plot(rows, path: Path):
    """Realistic-sensor survival and task done per scenario and controller (hatched: the
    ideal-sensor run fell, or did not do the task)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["controller"] for r in rows))
    fig, axes = plt.subplots(2, 1, figsize=(8, 6.4), sharex=True)
    width = 0.8 / len(names)
    for ax, key, ideal_fail, label in (
            (axes[0], "survival", lambda r: r["ideal"]["fell"], "survival"),
            (axes[1], "task_rate", lambda r: not r["ideal"]["task_done"], "task done")):
        for j, n in enumerate(names):
            mine = [r for r in rows if r["controller"] == n]
            x = np.arange(len(mine)) + (j - (len(names) - 1) / 2) * width
            rate = [r.get("realistic", {}).get(key, np.nan) for r in mine]
            bars = ax.bar(x, rate, width, label=n)
            for b, r in zip(bars, mine):
                if ideal_fail(r):
                    b.set_hatch("//")
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(f"{label}, realistic sensors")
    axes[1].set_xticks(np.arange(len(SCENARIOS)), SCENARIOS)
    axes[0].set_title("Paper scenarios: the paper's three controllers and two user laws "
                      "(hatched: fails with ideal sensors)", fontsize=9)
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, ncol=len(names), loc="lower center")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS / "controllers")
    ap.add_argument("--trials", type=int, default=None,
                    help=f"realistic-sensor trials per cell (default {DEFAULT_TRIALS}; quick 2; "
                         "0: ideal sensors only)")
    ap.add_argument("--residual", default=None,
                    help="the tuned residual's frozen file (default: "
                         "results/tune_residual/frozen_controller.json when it exists, else the "
                         "untrained residual)")
    ap.add_argument("--results", type=Path, default=RESULTS,
                    help="where the other studies' result files are read from")
    ap.add_argument("--quick", action="store_true", help="2 s scenarios, 2 trials (tests)")
    args = ap.parse_args(argv)
    if args.trials is None:
        args.trials = 2 if args.quick else DEFAULT_TRIALS
    if args.trials < 0:
        ap.error("--trials must be >= 0")
    residual = args.residual
    default_residual = args.results / "tune_residual" / "frozen_controller.json"
    if residual is None and default_residual.exists():
        residual = str(default_residual)
    try:
        controllers = laws(residual)
    except (OSError, ValueError) as err:
        ap.error(f"--residual: {err}")
    started = time.time()
    rows = scenario_rows(controllers, args.trials, args.quick)
    doc = {"schema": SCHEMA, "version": 1, "quick": args.quick,
           "controllers": list(controllers), "paper_controllers": list(PAPER),
           "user_controllers": list(USER), "residual_file": repo_relative(residual),
           "scenarios": rows, "studies": collect(args.results),
           "wall_time_s": time.time() - started, "provenance": provenance()}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "comparison.json", doc)
    plot(rows, args.out / "comparison.png")
    for r in rows:
        real = r.get("realistic")
        tail = (f"  realistic survived {real['survived']}/{real['trials']}, task done "
                f"{real['task_done']}/{real['trials']}" if real else "")
        print(f"{r['scenario']:>13} {r['controller']:>13}: fell={r['ideal']['fell']!s:5} "
              f"task={r['ideal']['task_done']!s:5} "
              f"max|θ|={r['ideal']['max_abs_pitch_deg']:5.1f}° "
              f"slip={r['ideal']['max_wheel_slip_mps']:.3f} m/s{tail}")
    return doc


if __name__ == "__main__":
    main()
