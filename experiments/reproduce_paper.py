"""Reproduce the paper's §4: four scenarios × three controllers, outcomes and figures.

    python experiments/reproduce_paper.py --out DIR [--robot robot.json] [--backend analytic]

Writes ``DIR/outcomes.json`` (a ``results`` list and the full configuration), one figure per
scenario in the style of Figs. 7–14 (``DIR/scenario_<name>.png``) and the Fig. 3 step response
(``DIR/fig3_step_response.png``). All twelve runs are one jitted, vmapped call.

The matrix is then run again under ``realistic_sensors()`` (MEMS IMU with a complementary-filter
pitch gated on |f| ≈ g, 4096-count wrapping encoders, current-measured torque, one-period
delays), ``--trials`` seeded noise realisations per cell (trial j uses
``fold_in(PRNGKey(--seed), j)`` in every cell):
``outcomes.json["realistic"]`` is a list of ``{scenario, controller, trials, survived, survival,
survival_ci95: [lo, hi], task_done, task_rate, task_ci95}`` (Wilson 95 %; the task outcome of
:mod:`twipjax.optimize.outcomes`: upright, driven and tracked), printed beside the deterministic
table and drawn in
``DIR/realistic_matrix.png``. ``outcomes.json["realistic_ungated_attitude"]`` holds the step_down
row again with the simple complementary filter (``attitude_accel_gate = 0``, the accelerometer
trusted in flight and at the landing): what the gate of ``realistic_sensors()`` buys.
``--trials 0`` skips both.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_robot, provenance  # noqa: E402
from linear_analysis import plot_step_response  # noqa: E402

from twipjax.control.controller import paper_controller  # noqa: E402
from twipjax.dynamics.sensors import realistic_sensors, validate_sensors  # noqa: E402
from twipjax.dynamics.surface import FLOOR  # noqa: E402
from twipjax.jsonio import atomic_write_json  # noqa: E402
from twipjax.optimize import reproduce  # noqa: E402
from twipjax.optimize.monte_carlo import wilson_interval  # noqa: E402
from twipjax.optimize.outcomes import outcome  # noqa: E402
from twipjax.optimize.paper_outcomes import PAPER_REPORTED  # noqa: E402
from twipjax.scenarios import DURATION, SCENARIOS, paper_scenario  # noqa: E402
from twipjax.sim import FALL_ANGLE, task_definition  # noqa: E402

BACKENDS = {"analytic": "full", "mjx": "mjx", "mjx_static": "mjx_static"}
DEFAULT_TRIALS = 32


def realistic_matrix(robot, cases, data, ctrl, plant, trials, seed, sensors=None):
    """The cells of ``cases`` under ``sensors`` (default ``realistic_sensors()``), ``trials``
    seeded runs each."""
    if trials == 0:
        return []
    sensors = validate_sensors(realistic_sensors() if sensors is None else sensors)
    run = jax.jit(lambda d, c: reproduce.simulate_grid_trials(robot, d, c, trials, sensors, seed,
                                                              plant))
    summary = jax.block_until_ready(run(data, ctrl))
    survived = ~(np.asarray(summary.fell) | np.asarray(summary.diverged))
    done = survived & np.asarray(summary.task_done)
    out = []
    for (name, mode), row, task in zip(cases, survived, done):
        k, j = int(row.sum()), int(task.sum())
        out.append({"scenario": name, "controller": mode, "trials": trials, "survived": k,
                    "survival": k / trials, "survival_ci95": list(wilson_interval(k, trials)),
                    "task_done": j, "task_rate": j / trials,
                    "task_ci95": list(wilson_interval(j, trials))})
    return out


def plot_realistic(realistic, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), sharey=True)
    width = 0.26
    for ax, (key, ci, label) in zip(axes, (("survival", "survival_ci95", "survival"),
                                           ("task_rate", "task_ci95", "task done (upright, "
                                                                      "drove, tracked)"))):
        for j, mode in enumerate(reproduce.CONTROLLERS):
            rows = [r for r in realistic if r["controller"] == mode]
            x = np.arange(len(rows)) + (j - 1) * width
            s = np.array([r[key] for r in rows])
            lo, hi = np.array([r[ci] for r in rows]).T
            ax.bar(x, s, width, label=mode, yerr=[s - lo, hi - s], capsize=3)
        ax.set_xticks(np.arange(len(SCENARIOS)))
        ax.set_xticklabels(SCENARIOS)
        ax.set(ylabel=label, ylim=(0, 1.05), title=label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Paper matrix under realistic sensors ({realistic[0]['trials']} trials a cell, "
                 "Wilson 95 %)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def event_index(info, traj_x):
    """First period at which the robot reaches the scenario's ice or step edge."""
    starts = [a for a, _, _ in info.ice] + ([info.step_x] if info.step_x is not None else [])
    x0 = min(starts)
    hit = np.nonzero(traj_x >= x0)[0]
    return int(hit[0]) if hit.size else len(traj_x) - 1


def shade_events(ax, t, traj, i, info):
    on_ice = np.asarray(traj.mu_k[i]).min(axis=1) < FLOOR[1]  # a wheel on less than the floor's μ_k
    airborne = np.asarray(traj.normal_force[i]) <= 0
    for mask, color, label in ((on_ice, "tab:cyan", "on ice"), (airborne, "tab:orange", "airborne")):
        if mask.any():
            ax.fill_between(t, 0, 1, where=mask, color=color, alpha=0.15, transform=ax.get_xaxis_transform(),
                            label=label, step="mid")


def plot_scenario(name, cases, traj, infos, eta_star, path, r):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [i for i, (s, _) in enumerate(cases) if s == name]
    ncol = 5 if name == "solo_wheel" else 4
    fig, axes = plt.subplots(len(rows), ncol, figsize=(4.2 * ncol, 2.8 * len(rows)), squeeze=False)
    info = infos[name]
    for row, i in enumerate(rows):
        mode = cases[i][1]
        t = np.asarray(traj.t[i])
        fell = np.asarray(traj.fallen[i])
        end = int(np.argmax(fell)) + 1 if fell.any() else len(t)
        sl = slice(0, end)
        ax = axes[row]
        ax[0].plot(t[sl], np.asarray(traj.v_ref[i])[sl], "k:", label="V_ref")
        ax[0].plot(t[sl], np.asarray(traj.info.v_wheel[i])[sl], label="V_wheel = rω")
        ax[0].plot(t[sl], np.asarray(traj.v[i])[sl], label="V_robot")
        ax[0].set(ylabel="velocity (m/s)")
        ax[1].plot(t[sl], np.asarray(traj.info.u_pitch[i])[sl], label="u_pitch")
        ax[1].plot(t[sl], np.asarray(traj.info.u_vel[i])[sl], label="u_vel")
        ax[1].plot(t[sl], np.asarray(traj.info.tau[i])[sl], label="τ", lw=0.8)
        tmax = np.abs(np.asarray(traj.info.tau_max[i])[sl])
        ax[1].plot(t[sl], tmax, "k--", lw=0.6, label="±|τ̂_max|")
        ax[1].plot(t[sl], -tmax, "k--", lw=0.6)
        ax[1].set(ylabel="torque (N·m)", ylim=(-35, 35))
        eta = np.asarray(traj.info.eta[i])[sl]
        ax[2].plot(t[sl], eta[:, 0], label="η_L")
        ax[2].plot(t[sl], eta[:, 1], label="η_R", lw=0.8)
        ax[2].axhline(eta_star, color="r", ls=":", label="η*")
        ax[2].set(ylabel="slip indicator η", ylim=(0, max(1.2, min(3.0, float(eta.max()) * 1.05))))
        ax[3].plot(t[sl], np.degrees(np.asarray(traj.pitch[i])[sl]), color="C3", label="θ")
        ax[3].axhline(math.degrees(FALL_ANGLE), color="k", ls=":", lw=0.8)
        ax[3].axhline(-math.degrees(FALL_ANGLE), color="k", ls=":", lw=0.8)
        ax[3].set(ylabel="pitch (deg, forward +)")
        if ncol == 5:
            wr = np.asarray(traj.wheel_rate[i])[sl] * r
            ax[4].plot(t[sl], wr[:, 0], label="V_L = rω_L")
            ax[4].plot(t[sl], wr[:, 1], label="V_R = rω_R")
            ax4b = ax[4].twinx()
            ax4b.plot(t[sl], np.degrees(np.asarray(traj.yaw[i])[sl]), "k", lw=0.8, label="yaw ψ")
            ax4b.set_ylabel("yaw (deg)")
            ax[4].set(ylabel="wheel speed (m/s)")
        status = f"fell at {t[end - 1]:.2f} s" if fell.any() else "upright"
        ax[0].set_title(f"{mode}: {status}", loc="left", fontsize=10)
        for a in ax:
            shade_events(a, t, traj, i, info)
            a.set_xlim(0, t[-1])
            a.grid(alpha=0.3)
            if row == len(rows) - 1:
                a.set_xlabel("time (s)")
        if row == 0:
            for a in ax:
                a.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Scenario '{name}' (shaded: robot on ice / wheels airborne)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--robot", default=None, help="robot JSON (twipjax.robot schema)")
    ap.add_argument("--backend", default="analytic", choices=sorted(BACKENDS),
                    help="analytic: the full twipjax model; mjx: MuJoCo MJX soft contacts with "
                         "μ = μ_k; mjx_static: the same with μ = μ_s")
    ap.add_argument("--trials", type=int, default=None,
                    help=f"seeded realistic-sensor trials per cell (default {DEFAULT_TRIALS} on the "
                         "analytic backend, 0 on MJX; 0: skip)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the realistic-sensor trials")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    if args.trials is None:
        args.trials = DEFAULT_TRIALS if args.backend == "analytic" else 0
    if args.trials < 0:
        ap.error("--trials must be >= 0")
    jax.config.update("jax_enable_x64", True)
    started = time.time()
    bar = tqdm(total=5, desc="reproduce_paper", unit="stage")

    robot = load_robot(args.robot)
    infos = {name: paper_scenario(name, robot)[1] for name in SCENARIOS}
    plant = BACKENDS[args.backend]
    cases, data, ctrl = reproduce.grid(robot, plant=plant)
    bar.set_postfix_str("compile + simulate 12 runs")
    bar.update()
    run = jax.jit(lambda d, c: reproduce.simulate_grid(robot, d, c, plant=plant))
    traj = jax.block_until_ready(run(data, ctrl))
    if any(not bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(traj)):
        raise FloatingPointError("a run produced NaN or inf; refusing to write results")
    outs = jax.vmap(outcome)(traj)
    sim_seconds = time.time() - started
    bar.set_postfix_str(f"realistic sensors: {args.trials} trials × 12 cells")
    bar.update()
    realistic = realistic_matrix(robot, cases, data, ctrl, plant, args.trials, args.seed)
    # the step_down row again with the simple (ungated) attitude filter: what the gate buys
    step_cases, step_data, step_ctrl = reproduce.grid(robot, scenarios=("step_down",), plant=plant)
    ungated = realistic_matrix(robot, step_cases, step_data, step_ctrl, plant, args.trials,
                               args.seed, realistic_sensors()._replace(attitude_accel_gate=0.0))
    realistic_seconds = time.time() - started - sim_seconds
    bar.set_postfix_str("outcomes")
    bar.update()

    results = []
    for i, (name, mode) in enumerate(cases):
        info = infos[name]
        x = np.asarray(traj.x[i])
        k = event_index(info, x)
        pitch_after = float(np.degrees(np.max(np.abs(np.asarray(traj.pitch[i])[k:]))))
        ice_end = max((b for _, b, _ in info.ice), default=None)
        fell = bool(outs.fell[i])
        paper_fell, paper_text = PAPER_REPORTED[(name, mode)]
        results.append({
            "scenario": name,
            "controller": mode,
            "fell": fell,
            "fall_time_s": float(outs.fall_time_s[i]) if fell else None,
            "max_abs_pitch_deg": float(outs.max_abs_pitch_deg[i]),
            "max_wheel_slip_mps": float(outs.max_wheel_slip_mps[i]),
            "final_position_m": float(outs.final_position_m[i]),
            "task_done": bool(outs.task_done[i]),
            "distance_m": float(outs.distance_m[i]),
            "ref_distance_m": float(outs.ref_distance_m[i]),
            "final_speed_error_mps": float(outs.final_speed_error_mps[i]),
            "max_abs_pitch_after_event_deg": pitch_after,
            "left_icy_section": (None if ice_end is None else bool(x[-1] >= ice_end and not fell)),
            "paper_fell": paper_fell,
            "paper_reports": paper_text,
            "agrees_with_paper": None if paper_fell is None else paper_fell == fell,
        })
    config = {
        "backend": args.backend,
        "plant": plant,
        "duration_s": DURATION,
        "control_period_s": float(paper_controller("proposed", model=robot).dt),
        "fall_angle_deg": math.degrees(FALL_ANGLE),
        "task": task_definition(),
        "sensors": "ideal",
        "realistic_sensors": {k: float(v) for k, v in realistic_sensors()._asdict().items()},
        "realistic_trials": args.trials, "realistic_seed": args.seed,
        "robot": robot._asdict(),
        "controllers": {m: {k: v for k, v in paper_controller(m, model=robot)._asdict().items()
                            if k != "model"} for m in reproduce.CONTROLLERS},
        "scenarios": {n: {"ice": [list(s) for s in i.ice], "step_x": i.step_x}
                      for n, i in infos.items()},
    }
    doc = {
        "schema": "twipjax.paper_outcomes", "version": 2, "results": results,
        "realistic": realistic, "realistic_ungated_attitude": ungated,
        "configuration": config, "simulation_wall_time_s": sim_seconds,
        "realistic_wall_time_s": realistic_seconds, "provenance": provenance(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "outcomes.json", doc)
    bar.set_postfix_str("figures")
    bar.update()
    if not args.no_figures:
        eta_star = float(paper_controller("proposed").eta_threshold)
        for name in SCENARIOS:
            plot_scenario(name, cases, traj, infos, eta_star, args.out / f"scenario_{name}.png",
                          robot.r)
        if realistic:
            plot_realistic(realistic, args.out / "realistic_matrix.png")
        plot_step_response(robot, args.out / "fig3_step_response.png")
    bar.update()
    bar.close()

    print(f"\n{'scenario':13s} {'controller':10s} {'fell':>6s} {'t_fall':>7s} {'max|θ|':>7s} "
          f"{'slip':>7s} {'x_end':>7s} {'task':>5s}  paper")
    for r in results:
        tf = f"{r['fall_time_s']:.2f}" if r["fell"] else "-"
        paper = {True: "falls", False: "upright", None: "-"}[r["paper_fell"]]
        print(f"{r['scenario']:13s} {r['controller']:10s} {str(r['fell']):>6s} {tf:>7s} "
              f"{r['max_abs_pitch_deg']:7.1f} {r['max_wheel_slip_mps']:7.3f} "
              f"{r['final_position_m']:7.2f} {'done' if r['task_done'] else 'no':>5s}  {paper}")
    if realistic:
        print(f"\nrealistic sensors ({args.trials} seeded trials per cell): survival / task done "
              "[Wilson 95 %]")
        print(f"{'scenario':13s} " + " ".join(f"{m:>27s}" for m in reproduce.CONTROLLERS))
        for name in SCENARIOS:
            cells = {r["controller"]: r for r in realistic if r["scenario"] == name}
            print(f"{name:13s} " + " ".join(
                f"{cells[m]['survival']:5.3f} / {cells[m]['task_rate']:5.3f} "
                f"[{cells[m]['task_ci95'][0]:.2f}, {cells[m]['task_ci95'][1]:.2f}]"
                for m in reproduce.CONTROLLERS))
        cells = {r["controller"]: r for r in ungated}
        print(f"{'(ungated)':13s} " + " ".join(
            f"{cells[m]['survival']:6.3f} [{cells[m]['survival_ci95'][0]:.2f}, "
            f"{cells[m]['survival_ci95'][1]:.2f}]" for m in reproduce.CONTROLLERS)
            + "  step_down, simple attitude filter")
    print(f"simulation {sim_seconds:.1f} s (compile included), realistic trials "
          f"{realistic_seconds:.1f} s, total {time.time() - started:.1f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
