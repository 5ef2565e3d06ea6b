"""Chattering-free switching: plain, hysteresis, filtered-indicator and blended limiters compared.

    python experiments/chattering.py --out DIR [--variants plain,hysteresis,filtered,blend]
        [--steps K] [--batch B] [--samples N] [--seed S] [--quick]

Each variant's own parameters (and η*) are tuned with the tuning pipeline (smooth law, chattering
term on; ``experiments/_switch_study.py``), then frozen. The exact law of every variant, untuned
and tuned, is then measured on held-out Monte-Carlo surfaces (seed + 1000): the paper's
acceleration profile over random ice and model/sensor uncertainty, the random scenario, and the
acceleration samples again with perfect sensors; and on the paper's deterministic acceleration
scenario (full model, ideal sensors). Metrics: survival,
switchings per second, band-passed pitch RMS over the limiting episode and detection delay from
the slip onset (:mod:`twipjax.optimize.switching`). Writes ``DIR/results.json``, ``DIR/table.md``,
``DIR/traces.png``, ``DIR/metrics.png`` and one frozen JSON per tuned variant
(``DIR/variants/``). Rerunning the same command resumes after the last tuned variant.
The docs' figures are ``experiments/results/chattering/results.json`` (this command's
defaults); ``--check`` re-runs and compares with it (exit 1 on a difference).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import _switch_study as st  # noqa: E402
from _common import load_robot, provenance  # noqa: E402
from _results import COMMITTED, check  # noqa: E402

from twipjax.jsonio import atomic_write_json, atomic_write_text  # noqa: E402

DEFAULT = ("plain", "hysteresis", "filtered", "blend")


def main(argv=None, label="chattering.py", default=DEFAULT, extra=None, description=__doc__):
    study = label.removesuffix(".py")
    args = st.parse(argv, description, default, COMMITTED / study / "results.json")
    robot = load_robot(args.robot)
    t0 = time.time()
    tuned = st.run_variants(args.out, args.names, robot, args, label)
    controllers = {}
    for n in args.names:
        controllers[f"{n} (untuned)"] = st.untuned(n, robot)
        controllers[f"{n} (tuned)"] = tuned[n]
    held_out = args.seed + 1000
    tables, raw = {}, {}
    for scenario in ("acceleration", "random"):
        raw[scenario] = st.evaluate_mc(controllers, robot, args.samples, held_out, scenario)
        tables[scenario] = st.table(raw[scenario])
    # the same acceleration samples with perfect sensors: detection delays without noise
    raw["acceleration, ideal sensors"] = st.evaluate_mc(controllers, robot, args.samples, held_out,
                                                        "acceleration", overrides=st.IDEAL_SENSORS)
    tables["acceleration, ideal sensors"] = st.table(raw["acceleration, ideal sensors"])
    det, traj, info = st.paper_acceleration_runs(
        {f"{n} (tuned)": tuned[n] for n in args.names} | {"plain (paper)": st.untuned("plain", robot)},
        robot, duration=4.0 if args.quick else 8.0)
    result = {
        "schema": "twipjax.switch_study", "version": 1, "study": label,
        "config": {"variants": args.names, "steps": args.steps, "batch": args.batch,
                   "samples": args.samples, "seed": args.seed, "held_out_seed": held_out,
                   "horizon_periods": args.horizon, "quick": args.quick,
                   "loss_weights": st.WEIGHTS._asdict()},
        "tuned": {n: st.describe(tuned[n]) for n in args.names},
        "monte_carlo": tables,
        "paper_acceleration_ideal": det,
        "wall_time_s": time.time() - t0,
        "provenance": provenance(),
    }
    if extra is not None:
        result.update(extra(args, robot, tuned, raw))
    atomic_write_json(args.out / "results.json", result)
    text = "".join(st.markdown(tables[s], f"Held-out Monte-Carlo, scenario {s!r}, "
                                          f"N = {args.samples}") + "\n" for s in tables)
    text += "**Paper acceleration scenario, full model, ideal sensors**\n\n"
    text += "| controller | fell | switchings/s | pitch osc. RMS (deg) | detection delay (ms) |\n"
    text += "|---|---|---|---|---|\n"
    for n, r in det.items():
        import math

        text += (f"| {n} | {bool(r['fell'])} | {r['switchings_per_s']:.1f} | "
                 f"{math.degrees(r['pitch_oscillation_rms']):.3f} | "
                 f"{1e3 * r['detection_delay_s']:.0f} |\n")
    atomic_write_text(args.out / "table.md", text)
    st.plot_traces(args.out / "traces.png", traj, list(det), info,
                   f"Paper acceleration scenario (ice 1-4 m), exact tuned variants ({label})")
    st.plot_bars(args.out / "metrics.png", tables, f"Held-out Monte-Carlo ({label})")
    print(text)
    print(f"wrote {args.out}/results.json, table.md, traces.png, metrics.png "
          f"({time.time() - t0:.0f} s)")
    if args.check is not None:
        check(args.out / "results.json", args.check)
    return result


if __name__ == "__main__":
    main()
