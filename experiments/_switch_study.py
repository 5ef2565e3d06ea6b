"""Shared machinery of the switch studies (``chattering.py``, ``adaptive_threshold.py``).

Tuning: each variant's own fields (``twipjax.optimize.switching.VARIANTS``) are tuned with the
tuning pipeline of ``experiments/tune.py`` (the smooth loss of :mod:`twipjax.optimize.tuning`,
Adam with global-norm clipping, the same temperature/horizon schedules, NaN steps skipped), with
the chattering term of the loss switched on. Evaluation: the exact (T = 0) law, frozen, on
held-out Monte-Carlo surfaces (another seed) with :func:`simulate_switching_metrics`.

Each finished variant is written atomically to ``DIR/variants/<name>.json``; a rerun with the
same configuration skips the variants already done (resume).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
from _common import f32, git_commit  # noqa: E402
from _results import add_check_argument  # noqa: E402
from tune import schedules  # noqa: E402

from twipjax.control.controller import (  # noqa: E402
    SwitchingParams,
    paper_controller,
    params_from_frozen,
)
from twipjax.control.frozen import FrozenController, config_from_params  # noqa: E402
from twipjax.dynamics.surface import FLOOR  # noqa: E402
from twipjax.jsonio import atomic_write_json, read_json  # noqa: E402
from twipjax.optimize import monte_carlo as mc  # noqa: E402
from twipjax.optimize import switching as swm  # noqa: E402
from twipjax.optimize import tuning as tu  # noqa: E402
from twipjax.scenarios import stack  # noqa: E402

DT = 1e-3
VARIANT_SCHEMA = "twipjax.switch_variant"
WEIGHTS = tu.LossWeights(chatter=1.0)


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def tune_variant(name, robot, steps, batch, seed, lr, horizon_periods, quick):
    """Tune one variant's fields from the paper's controller; returns (ControllerParams, history)."""
    var = swm.variant(name)
    fields = tu.check_fields(var.fields)
    start = paper_controller("proposed", model=robot, switching=var.switching)
    base = f32(start)
    u = f32(tu.from_controller(start))
    dist = mc.Distributions()
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    opt_state = optimizer.init(u)

    def loss_fn(u, idx, horizon, temperature, friction_t):
        return tu.batch_loss(u, idx, base, seed, dist, robot, horizon_periods, horizon, temperature,
                             friction_t, WEIGHTS, "random", fields)

    value_and_grad = jax.jit(jax.value_and_grad(loss_fn))
    history = []
    bar = tqdm(range(steps), desc=f"tune {name}", unit="step", leave=False)
    for k in bar:
        temperature, friction_t, horizon = schedules(k, steps, horizon_periods, quick)
        offset = 0 if quick else k * batch
        loss, grads = value_and_grad(u, jnp.arange(offset, offset + batch), horizon, temperature,
                                     friction_t)
        u, opt_state, skipped = tu.safe_update(optimizer, loss, grads, opt_state, u)
        history.append({"step": k, "loss": None if skipped else float(loss), "skipped": skipped})
        if skipped:
            tqdm.write(f"{name} step {k}: non-finite loss or gradient; update skipped")
        bar.set_postfix(loss=f"{float(loss):.4g}")
    bar.close()
    tuned = tu.to_controller(u, base, fields)._replace(temperature=0.0)
    return jax.tree.map(np.asarray, tuned)._replace(mode=2, model=robot), history


def describe(ctrl) -> dict:
    sw = ctrl.switching
    return {"eta_threshold": float(ctrl.eta_threshold), "alpha": float(ctrl.alpha),
            "gains": np.asarray(ctrl.gains, float).tolist(),
            "switching": {f: float(getattr(sw, f)) for f in SwitchingParams._fields}}


def run_variants(out: Path, names, robot, args, label: str):
    """Tune (or resume) each variant; write DIR/variants/<name>.json and the frozen JSON."""
    config = {"steps": args.steps, "batch": args.batch, "seed": args.seed, "lr": args.lr,
              "quick": args.quick, "horizon_periods": args.horizon, "robot": robot._asdict(),
              "weights": WEIGHTS._asdict()}
    digest = config_hash(config)
    folder = out / "variants"
    folder.mkdir(parents=True, exist_ok=True)
    tuned = {}
    for name in names:
        path = folder / f"{name}.json"
        if path.exists():
            doc = read_json(path)
            if doc.get("schema") == VARIANT_SCHEMA and doc.get("config_hash") == digest:
                print(f"{name}: already tuned (resume)")
                frozen = FrozenController.load(folder / f"{name}_frozen_controller.json")
                tuned[name] = params_from_frozen(frozen.config, robot)
                continue
        t0 = time.time()
        ctrl, history = tune_variant(name, robot, args.steps, args.batch, args.seed, args.lr,
                                     args.horizon, args.quick)
        wall = time.time() - t0
        final = next((h["loss"] for h in reversed(history) if h["loss"] is not None), None)
        frozen = FrozenController(config_from_params(ctrl, {
            "source": f"experiments/{label} (variant {name}, {args.steps} steps, batch {args.batch})",
            "loss": final, "seed": args.seed, "git_commit": git_commit()}))
        frozen.save(folder / f"{name}_frozen_controller.json")
        atomic_write_json(path, {"schema": VARIANT_SCHEMA, "version": 1, "config_hash": digest,
                                 "variant": name, "fields": list(swm.variant(name).fields),
                                 "wall_time_s": wall, "history": history, "tuned": describe(ctrl)})
        tuned[name] = ctrl
        print(f"{name}: tuned in {wall:.0f} s, {describe(ctrl)['switching']}, "
              f"η* {float(ctrl.eta_threshold):.4f}")
    return tuned


def untuned(name, robot):
    return paper_controller("proposed", model=robot, switching=swm.variant(name).switching)


IDEAL_SENSORS = {"noise_scale": [0.0, 0.0], "bias_scale": [0.0, 0.0], "encoder_cpr": [0.0, 0.0],
                 "sensor_delay": [0.0, 0.0], "attitude_time_constant": [0.0, 0.0]}
"""Distribution overrides for the ideal-sensor evaluation (detection delays without noise)."""


def evaluate_mc(controllers: dict, robot, samples, seed, scenario, chunk=512, duration=8.0,
                overrides=None):
    """Exact metrics of every controller on the same held-out samples: {name: {metric: (N,)}}."""
    names = list(controllers)
    ctrls = f32(stack([controllers[n] for n in names]))
    dist = mc.distributions_from_dict(overrides or {})
    run = jax.jit(lambda idx: mc.run_chunk(idx, seed, dist, robot, ctrls, scenario=scenario,
                                           duration=duration,
                                           evaluate=swm.simulate_switching_metrics))
    parts = []
    for a in tqdm(range(0, samples, chunk), desc=f"evaluate {scenario}", unit="chunk", leave=False):
        _, m = run(jnp.arange(a, min(a + chunk, samples)))
        parts.append(jax.tree.map(np.asarray, m))
    m = jax.tree.map(lambda *x: np.concatenate(x), *parts)
    if m.diverged.any():
        print(f"warning: {int(m.diverged.sum())} diverged runs (counted as failures)")
    return {n: {f: getattr(m, f)[:, i] for f in m._fields} for i, n in enumerate(names)}


def table(metrics: dict) -> dict:
    """Survival (Wilson 95 %) and metric medians per controller (host numpy)."""
    out = {}
    for name, m in metrics.items():
        ok = ~m["fell"] & ~m["diverged"]
        n = len(ok)
        det = m["detected"] & m["slipped"]
        engaged = m["limiting_episode_s"] > 0
        out[name] = {
            "samples": int(n),
            "survival_rate": float(ok.mean()),
            "survival_wilson95": list(mc.wilson_interval(int(ok.sum()), n)),
            "switchings_per_s_mean": float(m["switchings_per_s"].mean()),
            "switchings_per_s_median": float(np.median(m["switchings_per_s"])),
            "gate_variation_per_s_mean": float(m["gate_variation_per_s"].mean()),
            "pitch_oscillation_rms_deg_median": float(np.degrees(
                np.median(m["pitch_oscillation_rms"][engaged]))) if engaged.any() else None,
            "detection_rate": float(det.sum() / max(m["slipped"].sum(), 1)),
            "detection_delay_ms_median": float(1e3 * np.median(m["detection_delay_s"][det]))
            if det.any() else None,
            "detection_delay_ms_q90": float(1e3 * np.quantile(m["detection_delay_s"][det], 0.9))
            if det.any() else None,
            "max_abs_pitch_deg_median": float(np.degrees(np.median(m["max_abs_pitch"]))),
            "tracking_rms_mps_median": float(np.median(m["tracking_rms"])),
        }
    return out


def parse(argv, description, default_variants, committed=None):
    import argparse

    ap = argparse.ArgumentParser(description=description,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--variants", default=",".join(default_variants),
                    help=f"comma-separated, from {list(swm.VARIANTS)}")
    ap.add_argument("--steps", type=int, default=None, help="tuning steps per variant (40; quick 3)")
    ap.add_argument("--batch", type=int, default=None, help="examples per step (16; quick 2)")
    ap.add_argument("--samples", type=int, default=None,
                    help="held-out Monte-Carlo samples per scenario (1000; quick 16)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--robot", default=None)
    ap.add_argument("--quick", action="store_true", help="a tiny run for tests")
    if committed is not None:
        add_check_argument(ap, committed)
    args = ap.parse_args(argv)
    args.steps = args.steps or (3 if args.quick else 40)
    args.batch = args.batch or (2 if args.quick else 16)
    args.samples = args.samples or (16 if args.quick else 1000)
    args.horizon = 1500 if args.quick else 6000
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    for n in names:
        try:
            swm.variant(n)
        except ValueError as e:
            ap.error(str(e))
    if args.steps <= 0 or args.batch <= 0 or args.samples <= 0:
        ap.error("--steps, --batch and --samples must be positive")
    args.names = names
    return args


def paper_acceleration_runs(controllers: dict, robot, duration=8.0):
    """The paper's acceleration scenario (full model, ideal sensors), exact law: metrics and
    trajectories per controller."""
    from twipjax import sim
    from twipjax.scenarios import paper_scenario, reference_at

    jax.config.update("jax_enable_x64", True)
    data, info = paper_scenario("acceleration", robot, duration=duration)
    names = list(controllers)
    ctrls = stack([jax.tree.map(lambda x: np.asarray(x, np.float64)
                                if np.asarray(x).dtype.kind == "f" else np.asarray(x),
                                controllers[n])._replace(model=robot) for n in names])
    ref = data.reference
    n_steps = ref.v_ref.shape[0]
    metrics = jax.jit(jax.vmap(lambda c: swm.simulate_switching_metrics(
        "full", data.initial_state, reference_at(ref, DT), n_steps, robot, data.surface, c)))(ctrls)
    traj = jax.jit(jax.vmap(lambda c: sim.simulate("full", data.initial_state, ref, robot,
                                                   data.surface, c)))(ctrls)
    jax.config.update("jax_enable_x64", False)
    m = jax.tree.map(np.asarray, metrics)
    per = {n: {f: float(getattr(m, f)[i]) for f in m._fields} for i, n in enumerate(names)}
    return per, jax.tree.map(np.asarray, traj), info


def markdown(rows: dict, title: str) -> str:
    head = ("| controller | survival [95 %] | switchings/s (mean) | pitch osc. RMS (deg, median) "
            "| detection delay (ms, median / q90) | tracking RMS (m/s) |")
    lines = [f"**{title}**", "", head, "|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lo, hi = r["survival_wilson95"]
        osc = r["pitch_oscillation_rms_deg_median"]
        d50, d90 = r["detection_delay_ms_median"], r["detection_delay_ms_q90"]
        lines.append(f"| {name} | {r['survival_rate']:.3f} [{lo:.3f}, {hi:.3f}] | "
                     f"{r['switchings_per_s_mean']:.1f} | "
                     f"{'-' if osc is None else f'{osc:.3f}'} | "
                     f"{'-' if d50 is None else f'{d50:.0f} / {d90:.0f}'} | "
                     f"{r['tracking_rms_mps_median']:.3f} |")
    return "\n".join(lines) + "\n"


def plot_traces(path, traj, names, info, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(traj.pitch.shape[1]) * DT
    fig = plt.figure(figsize=(10, 9))
    ax = [fig.add_subplot(3, 1, 1)]
    ax.append(fig.add_subplot(3, 1, 2))
    ax.append(fig.add_subplot(3, 1, 3, sharex=ax[0]))
    engaged = np.nonzero(traj.info.limiter.max(axis=0) >= 0.5)[0]
    t0 = t[engaged[0]] if engaged.size else 3.0
    for i, n in enumerate(names):
        ax[0].plot(t, np.degrees(traj.pitch[i]), lw=0.9, label=n)
        ax[1].step(t, traj.info.limiter[i] + 1.2 * i, where="post", lw=0.8, label=n)
        ax[2].plot(t, traj.v[i], lw=0.9, label=n)
    ax[2].plot(t, traj.v_ref[0], "k:", label="V_ref")
    ax[0].set(ylabel="pitch (deg)", title=title)
    ax[1].set(ylabel="limiter gate (offset 1.2 per variant)", xlim=(t0 - 0.01, t0 + 0.15),
              xlabel="time (s), zoom on the first 150 ms of limiting: every on/off is visible")
    ax[2].set(ylabel="V (m/s)", xlabel="time (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, ncol=3)
    on_ice = traj.mu_k[0].min(axis=1) < FLOOR[1]  # a wheel on less than the floor's μ_k
    for a in (ax[0], ax[2]):
        a.fill_between(t, 0, 1, where=on_ice, color="tab:cyan", alpha=0.12,
                       transform=a.get_xaxis_transform())
    ax[0].set_xlim(1.5, 5.0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_bars(path, tables: dict, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("survival_rate", "survival"), ("switchings_per_s_mean", "switchings / s"),
            ("pitch_oscillation_rms_deg_median", "pitch osc. RMS (deg)"),
            ("detection_delay_ms_median", "detection delay (ms)")]
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.6))
    scen = list(tables)
    names = list(tables[scen[0]])
    width = 0.8 / len(scen)
    for a, (k, label) in zip(axes, keys):
        for j, sc in enumerate(scen):
            vals = [tables[sc][n][k] if tables[sc][n][k] is not None else np.nan for n in names]
            a.bar(np.arange(len(names)) + j * width, vals, width, label=sc)
        a.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=45, ha="right",
                     fontsize=8)
        a.set_title(label)
        a.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
