"""Worst-case surfaces: a gradient adversary over the ice patch, checked by exact simulation.

    python experiments/worst_case.py --out DIR [--controllers pid,mtte,proposed] [--starts K]
        [--steps S] [--seed S] [--quick]

1. **Smallest μ_k survived.** For each controller and each of the paper's ice scenarios, the
   paper's layout with μ_k swept over a grid (μ_s = 2 μ_k), full model, exact law. Reported: the
   smallest μ_k of the grid above which the controller survives every grid point.
2. **Gradient adversary** (:mod:`twipjax.optimize.adversary`). From K random starts in the box,
   S Adam ascent steps on the smooth fall objective with respect to (patch start, length, μ_k),
   longitudinal model; every iterate of every start is then simulated exactly and counted if the
   robot falls. The worst layouts are re-checked on the exact full model.
3. **Random search at the same budget.** The same number of rollouts (K × S, one per gradient
   evaluation — a gradient costs more, so this budget favours the adversary) and, separately, the
   same wall time, drawn uniformly from the box, exact law.

Writes ``DIR/results.json``, ``DIR/table.md`` and ``DIR/worst_case.png``. The docs' figures
are ``experiments/results/worst_case/results.json`` (``--starts 12 --steps 20``); ``--check``
re-runs and compares with it, all but the random search at equal wall time, which depends on the
machine's speed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
from _common import f32, load_robot, provenance  # noqa: E402
from _results import COMMITTED, add_check_argument, check  # noqa: E402

from twipjax.control.controller import MODES, paper_controller  # noqa: E402
from twipjax.jsonio import atomic_write_json, atomic_write_text  # noqa: E402
from twipjax.optimize import adversary as adv  # noqa: E402
from twipjax.optimize import reproduce  # noqa: E402
from twipjax.scenarios import stack  # noqa: E402

MU_GRID = tuple(np.round(np.arange(0.02, 0.41, 0.02), 3))
ADVERSARY_SCENARIOS = ("acceleration", "deceleration")


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--controllers", default="pid,mtte,proposed")
    ap.add_argument("--starts", type=int, default=None, help="adversary starts (16; quick 2)")
    ap.add_argument("--steps", type=int, default=None, help="ascent steps (25; quick 3)")
    ap.add_argument("--lr", type=float, default=0.3)
    ap.add_argument("--mu-k", type=float, nargs=2, default=(0.08, 0.6), metavar=("LOW", "HIGH"),
                    help="the box's μ_k range")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robot", default=None)
    ap.add_argument("--quick", action="store_true")
    add_check_argument(ap, COMMITTED / "worst_case" / "results.json")
    args = ap.parse_args(argv)
    args.starts = args.starts or (2 if args.quick else 16)
    args.steps = args.steps or (3 if args.quick else 25)
    args.names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for c in args.names:
        if c not in MODES:
            ap.error(f"unknown controller {c!r}; expected some of {list(MODES)}")
    if args.starts <= 0 or args.steps <= 0:
        ap.error("--starts and --steps must be positive")
    try:
        args.box = adv.check_box(adv.SurfaceBox(mu_k=tuple(args.mu_k)))
    except ValueError as e:
        ap.error(str(e))
    return args



def smallest_mu(names, robot, quick):
    """{scenario: {controller: {"fell": {mu: bool}, "smallest_mu_k_all_above_survive": mu}}}."""
    jax.config.update("jax_enable_x64", True)
    grid = MU_GRID[::4] if quick else MU_GRID
    out = {}
    ctrls = [paper_controller(n, model=robot) for n in names]
    # scenario and controller are data of the same shapes: one compile serves all three scenarios
    outcomes = jax.jit(lambda d, c: reproduce.grid_outcomes(robot, d, c))
    for scenario in ("acceleration", "deceleration", "solo_wheel"):
        cases, data, ctrl = reproduce.ice_sweep(robot, scenario, ctrls, grid,
                                                duration=4.0 if quick else 8.0)
        fell = np.asarray(outcomes(data, ctrl).fell)
        keys = [(mu, names[i]) for mu, i in cases]
        out[scenario] = {}
        for n in names:
            f = {mu: bool(fell[i]) for i, (mu, m) in enumerate(keys) if m == n}
            mus = sorted(f)
            above = None
            for mu in reversed(mus):
                if f[mu]:
                    break
                above = mu
            out[scenario][n] = {"fell": {str(m): v for m, v in f.items()},
                                "smallest_mu_k_all_above_survive": above}
    jax.config.update("jax_enable_x64", False)
    return out


class Evaluators(NamedTuple):
    """One scenario's jitted programs; the controller is an argument (its mode is data), so the
    three controllers share one compile of each."""

    objective: Any  # (z (K, 3), controller) -> (smooth objective (K,), gradient (K, 3))
    exact: Any  # (SurfaceParams of (K,), controller) -> sim.Summary, longitudinal, exact law


def evaluators(scenario, robot, box, steps_sim):
    objective = jax.jit(jax.vmap(jax.value_and_grad(
        lambda z, c: adv.fall_objective(z, box, scenario, c, robot, steps_sim)), in_axes=(0, None)))
    exact = jax.jit(jax.vmap(lambda p, c: adv.exact_summary(p, box, scenario, c, robot, steps_sim),
                             in_axes=(0, None)))
    return Evaluators(objective, exact)


def adversary_run(name, ev: Evaluators, robot, box, args):
    ctrl = f32(paper_controller(name, model=robot))
    budget = args.starts * args.steps

    def exact(params):  # in chunks of ``budget`` rollouts: one compiled shape
        n = params.mu_k.shape[0]
        pad = -n % budget
        padded = jax.tree.map(lambda a: jnp.concatenate([a, jnp.broadcast_to(a[-1:], (pad,))]), params)
        chunks = [jax.tree.map(lambda a, i=i: a[i:i + budget], padded) for i in range(0, n + pad, budget)]
        out = [jax.tree.map(np.asarray, ev.exact(c, ctrl)) for c in chunks]
        return jax.tree.map(lambda *a: np.concatenate(a)[:n], *out)

    key = jax.random.PRNGKey(args.seed)
    z = jax.random.normal(key, (args.starts, 3))
    opt = optax.adam(args.lr)
    state = opt.init(z)
    ev.objective(z, ctrl)[0].block_until_ready()  # compile (once per scenario)
    exact(jax.vmap(lambda zz: adv.to_params(zz, box))(z))
    visited, values = [], []
    t0 = time.time()
    for _ in range(args.steps):
        v, g = ev.objective(z, ctrl)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        visited.append(z)
        values.append(np.asarray(v))
        updates, state = opt.update(-g, state, z)
        z = optax.apply_updates(z, updates)
    jax.block_until_ready(z)
    t_grad = time.time() - t0
    zs = jnp.concatenate(visited)
    params = jax.vmap(lambda zz: adv.to_params(zz, box))(zs)
    t0 = time.time()
    o = exact(params)
    t_exact = time.time() - t0
    per_rollout = t_exact / len(zs)
    same_wall = max(budget, int(t_grad / per_rollout))
    # the first ``budget`` keys are the same for any count (threefry split is prefix-stable), so
    # the same-rollouts baseline does not depend on the machine's speed
    keys = jax.random.split(jax.random.PRNGKey(args.seed + 99), same_wall)
    rand_params = jax.vmap(lambda k: adv.sample_box(k, box))(keys)
    r = exact(rand_params)
    p = jax.tree.map(np.asarray, params)
    falls = np.nonzero(o.fell)[0]
    worst = []
    objective = np.concatenate(values)  # rank by the smooth objective (the peak lean after 1 s)
    order = np.argsort(-objective)[:3]
    for i in (falls[np.argsort(-objective[falls])][:3] if falls.size else order):
        worst.append({"patch_start_m": float(p.patch_start[i]), "patch_length_m": float(p.patch_length[i]),
                      "mu_k": float(p.mu_k[i]), "fell_longitudinal": bool(o.fell[i]),
                      "objective_deg": float(np.degrees(objective[i])),
                      "max_abs_pitch_deg": float(np.degrees(o.max_abs_pitch[i]))})
    rp = jax.tree.map(np.asarray, rand_params)
    rfalls = np.nonzero(r.fell[:budget])[0]
    return {
        "adversary": {"rollouts": int(budget), "gradient_wall_time_s": t_grad,
                      "falls": int(o.fell.sum()),
                      "first_fall_at_rollout": int(falls[0]) if falls.size else None,
                      "objective_first": float(values[0].mean()),
                      "objective_last": float(values[-1].mean()),
                      "min_mu_k_visited": float(p.mu_k.min()), "worst": worst},
        "random_same_rollouts": {"rollouts": int(budget), "falls": int(r.fell[:budget].sum()),
                                 "min_mu_k_fell": float(rp.mu_k[rfalls].min()) if rfalls.size else None},
        "random_same_wall_time": {"rollouts": int(same_wall), "falls": int(r.fell.sum())},
        "trace": {"mu_k": p.mu_k.tolist(), "patch_start": p.patch_start.tolist(),
                  "fell": o.fell.tolist(), "random_mu_k": rp.mu_k[:budget].tolist(),
                  "random_start": rp.patch_start[:budget].tolist(),
                  "random_fell": r.fell[:budget].tolist()},
    }


def recheck_full(worsts, names, scenario, robot, box):
    """Exact full-model outcome (float64) of every controller's worst layouts, in one vmapped
    compile per scenario: ``worsts[i]`` are controller ``names[i]``'s, padded to three."""
    jax.config.update("jax_enable_x64", True)
    layouts, ctrls = [], []
    for name, worst in zip(names, worsts):
        c = paper_controller(name, model=robot)
        for w in (worst + worst[-1:] * 3)[:3]:
            layouts.append(adv.SurfaceParams(np.float64(w["patch_start_m"]), np.float64(w["patch_length_m"]),
                                             np.float64(w["mu_k"])))
            ctrls.append(c)
    p, c = stack(layouts), stack(ctrls)
    fell = np.asarray(jax.jit(jax.vmap(lambda p, c: adv.exact_summary(
        p, box, scenario, c, robot, 8000, plant="full")))(p, c).fell)
    for i, worst in enumerate(worsts):
        for j, w in enumerate(worst):
            w["fell_full_model"] = bool(fell[3 * i + j])
    jax.config.update("jax_enable_x64", False)


def main(argv=None):
    args = parse(argv)
    robot = load_robot(args.robot)
    t0 = time.time()
    steps_sim = 4000 if args.quick else 6000
    table = smallest_mu(args.names, robot, args.quick)
    attacks = {}
    for scenario in ADVERSARY_SCENARIOS:
        ev = evaluators(scenario, robot, args.box, steps_sim)
        for name in tqdm(args.names, desc=f"adversary {scenario}", unit="controller"):
            attacks.setdefault(scenario, {})[name] = adversary_run(name, ev, robot, args.box, args)
        recheck_full([attacks[scenario][n]["adversary"]["worst"] for n in args.names], args.names,
                     scenario, robot, args.box)
    result = {"schema": "twipjax.worst_case", "version": 1,
              "config": {"controllers": args.names, "starts": args.starts, "steps": args.steps,
                         "lr": args.lr, "box": args.box._asdict(), "seed": args.seed,
                         "horizon_periods": steps_sim, "quick": args.quick},
              "smallest_mu_k": table,
              "adversary": {s: {n: {k: v for k, v in r.items() if k != "trace"} for n, r in d.items()}
                            for s, d in attacks.items()},
              "wall_time_s": time.time() - t0, "provenance": provenance()}
    atomic_write_json(args.out / "results.json", result)
    lines = ["| scenario | " + " | ".join(args.names) + " |", "|---|" + "---|" * len(args.names)]
    for s, per in table.items():
        lines.append(f"| {s} | " + " | ".join(
            "-" if per[n]["smallest_mu_k_all_above_survive"] is None
            else f"{per[n]['smallest_mu_k_all_above_survive']:.2f}" for n in args.names) + " |")
    lines += ["", "| scenario | controller | adversary falls / rollouts | random falls (same rollouts) "
              "| random falls (same wall time) | worst layout found (start m, length m, μ_k: fell?) |",
              "|---|---|---|---|---|---|"]
    for s, per in attacks.items():
        for n, r in per.items():
            a, rr, rw = r["adversary"], r["random_same_rollouts"], r["random_same_wall_time"]
            w = a["worst"][0]
            lines.append(f"| {s} | {n} | {a['falls']} / {a['rollouts']} | {rr['falls']} / {rr['rollouts']} "
                         f"| {rw['falls']} / {rw['rollouts']} | {w['patch_start_m']:.2f}, "
                         f"{w['patch_length_m']:.2f}, {w['mu_k']:.3f}: "
                         f"{'fell' if w['fell_longitudinal'] else 'upright'} (full model: "
                         f"{'fell' if w['fell_full_model'] else 'upright'}) |")
    text = "\n".join(lines) + "\n"
    atomic_write_text(args.out / "table.md", text)
    plot(args.out / "worst_case.png", attacks)
    print(text)
    print(f"wrote {args.out}/results.json, table.md, worst_case.png ({time.time() - t0:.0f} s)")
    if args.check is not None:
        check(args.out / "results.json", args.check)
    return result


def plot(path, attacks):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(s, n) for s, d in attacks.items() for n in d]
    fig, axes = plt.subplots(1, len(rows), figsize=(3.6 * len(rows), 3.4), squeeze=False)
    for a, (s, n) in zip(axes[0], rows):
        tr = attacks[s][n]["trace"]
        rf = np.asarray(tr["random_fell"], bool)
        a.scatter(np.asarray(tr["random_start"])[~rf], np.asarray(tr["random_mu_k"])[~rf], s=6,
                  c="0.75", label="random, upright")
        a.scatter(np.asarray(tr["random_start"])[rf], np.asarray(tr["random_mu_k"])[rf], s=10,
                  c="tab:orange", label="random, fell")
        f = np.asarray(tr["fell"], bool)
        a.scatter(np.asarray(tr["patch_start"])[~f], np.asarray(tr["mu_k"])[~f], s=8, c="tab:blue",
                  label="adversary, upright")
        a.scatter(np.asarray(tr["patch_start"])[f], np.asarray(tr["mu_k"])[f], s=14, c="tab:red",
                  label="adversary, fell")
        a.set(title=f"{s} / {n}", xlabel="patch start (m)", ylabel="μ_k")
        a.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
