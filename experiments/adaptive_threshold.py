"""Friction-adaptive slip threshold η*(μ̂, d) against the best fixed η*, on held-out surfaces.

    python experiments/adaptive_threshold.py --out DIR [--steps K] [--batch B] [--samples N]
        [--seed S] [--quick]

The paper (§5) proposes making η* a function of the vehicle's possible maximum acceleration for
tracking the target speed and of the surface's friction. twipjax's law (``adaptive`` variant):
``η*_k = η* + k_μ μ̂_k + k_a d_k``, with μ̂ the online friction-in-use estimate |F̂_d| / (m g)
(low-passed, 50 ms) and d the wheel acceleration the velocity loop demands, as a fraction of
ω̇_max (:mod:`twipjax.control.controller`). Its three parameters (η*, k_μ, k_a) are learned by
gradient with the tuning pipeline; the best *fixed* η* is the ``plain`` variant tuned by the
same pipeline with the same budget. Both are frozen and compared with the exact law on held-out
Monte-Carlo surfaces (seed + 1000), plus survival against μ_k on the paper's acceleration and
deceleration layouts (full model). Outputs as ``experiments/chattering.py``, plus
``DIR/survival_vs_mu.png`` and ``DIR/adaptive_signals.png``. The docs' figures are
``experiments/results/adaptive_threshold/results.json`` (this command's defaults); ``--check``
re-runs and compares with it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from chattering import main as study_main  # noqa: E402

MUS = tuple(np.round(np.arange(0.02, 0.31, 0.02), 3))


def survival_vs_mu(args, robot, tuned, raw):
    """Fell/upright on the paper's layouts for μ_k in MUS (μ_s = 2 μ_k), full model, exact."""
    from twipjax.optimize import reproduce

    jax.config.update("jax_enable_x64", True)
    names = list(tuned)
    mus = MUS[::3] if args.quick else MUS
    ctrls = [jax.tree.map(lambda x: np.asarray(x, np.float64)
                          if np.asarray(x).dtype.kind == "f" else np.asarray(x),
                          tuned[n])._replace(model=robot) for n in names]
    out = {}
    outcomes = jax.jit(lambda d, c: reproduce.grid_outcomes(robot, d, c))  # one compile for both
    for scenario in ("acceleration", "deceleration"):
        cases, data, ctrl = reproduce.ice_sweep(robot, scenario, ctrls, mus,
                                                duration=4.0 if args.quick else 8.0)
        fell = np.asarray(outcomes(data, ctrl).fell)
        out[scenario] = {n: {str(mu): bool(fell[k]) for k, (mu, i) in enumerate(cases) if i == j}
                         for j, n in enumerate(names)}
    jax.config.update("jax_enable_x64", False)
    plot_mu(args.out / "survival_vs_mu.png", out)
    plot_signals(args.out / "adaptive_signals.png", robot, tuned)
    return {"fell_vs_mu_k_paper_layouts": out}


def plot_mu(path, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(out), figsize=(5.5 * len(out), 3.2), squeeze=False)
    for a, (scenario, per) in zip(axes[0], out.items()):
        for j, fell in enumerate(per.values()):
            mus = [float(m) for m in fell]
            a.scatter(mus, [j] * len(mus), c=["tab:red" if f else "tab:green" for f in fell.values()],
                      s=40)
        a.set_yticks(range(len(per)), list(per))
        a.set(xlabel="ice μ_k (μ_s = 2 μ_k)", title=f"{scenario}: red fell, green upright")
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_signals(path, robot, tuned):
    """η, the adaptive η*_k and μ̂ in the paper's acceleration scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twipjax import sim
    from twipjax.scenarios import paper_scenario

    jax.config.update("jax_enable_x64", True)
    d, _ = paper_scenario("acceleration", robot)
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for n, c in tuned.items():
        c = jax.tree.map(lambda x: np.asarray(x, np.float64)
                         if np.asarray(x).dtype.kind == "f" else np.asarray(x), c)._replace(model=robot)
        tr = jax.jit(lambda c: sim.simulate("full", d.initial_state, d.reference, robot, d.surface,
                                            c))(c)
        t = np.asarray(tr.t)
        ax[0].plot(t, np.asarray(tr.info.threshold), label=f"η*_k {n}")
        ax[1].plot(t, np.asarray(tr.info.friction_estimate), label=f"μ̂ {n}")
        if n.startswith("adaptive"):
            ax[0].plot(t, np.max(np.asarray(tr.info.eta), axis=1), lw=0.5, alpha=0.6,
                       label=f"max η ({n})")
    ax[1].axhline(0.1, color="k", ls=":", label="ice μ_k")
    ax[0].set(ylabel="η", ylim=(0, 1), title="Paper acceleration scenario: adaptive threshold")
    ax[1].set(ylabel="friction in use μ̂", xlabel="time (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    jax.config.update("jax_enable_x64", False)


if __name__ == "__main__":
    study_main(label="adaptive_threshold.py", default=("plain", "adaptive"), extra=survival_vs_mu,
               description=__doc__)
