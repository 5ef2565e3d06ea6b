"""Linear analysis of the paper's §2.2: transfer functions, Routh–Hurwitz and Fig. 3.

    python experiments/linear_analysis.py --out DIR [--robot robot.json] [--no-figures] [--check]

Writes ``DIR/linear_analysis.json`` (coefficients, transfer functions, closed-loop poles, the
Fig. 3 undershoot and lean, the stability of every gain sign pattern) and
``DIR/fig3_step_response.png``. The docs' figures are
``experiments/results/linear_analysis/linear_analysis.json``, written by
``--out experiments/results/linear_analysis --no-figures``; ``--check`` compares a fresh run with
it (exit 1 on a difference).
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_robot, provenance  # noqa: E402
from _results import COMMITTED, add_check_argument, check  # noqa: E402

from twipjax.dynamics import linear  # noqa: E402
from twipjax.jsonio import atomic_write_json  # noqa: E402

SIGN_PATTERN_SAMPLES = 20000
"""Log-uniform gain magnitudes, e^U(-4, 8), tried with each of the 16 sign patterns."""


def sign_pattern_table(params, samples=SIGN_PATTERN_SAMPLES, seed=0):
    mags = jnp.exp(jax.random.uniform(jax.random.PRNGKey(seed), (samples, 4), minval=-4, maxval=8))
    check = jax.jit(jax.vmap(lambda k: linear.is_stabilizing(k, params)))
    rows = []
    for signs in itertools.product((-1, 1), repeat=4):
        frac = float(jnp.mean(check(mags * jnp.array(signs, dtype=float))))
        rows.append({"signs": list(signs), "fraction_stable": frac})
    return rows


def plot_step_response(params, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, v, theta = (np.asarray(x) for x in linear.step_response(params, duration=10.0))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax1.plot(t, v, label="V")
    ax1.axhline(1.0, color="k", ls=":", lw=0.8, label="V_ref")
    ax1.set(xlabel="time (s)", ylabel="velocity (m/s)", title="(a) velocity response")
    ax1.legend(loc="upper left")
    ax1.inset_axes([0.45, 0.15, 0.5, 0.4]).plot(t[t < 0.6], v[t < 0.6])
    ax2.plot(t, np.degrees(theta), color="C1")
    ax2.set(xlabel="time (s)", ylabel="pitch θ (deg, forward lean +)", title="(b) pitch response")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.suptitle("Unit step of V_ref, linearised TWIP with gains [-120, -15, -15, -1.2]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--robot", default=None, help="robot JSON (twipjax.robot schema)")
    ap.add_argument("--no-figures", action="store_true")
    add_check_argument(ap, COMMITTED / "linear_analysis" / "linear_analysis.json")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    params = load_robot(args.robot)
    tfs = linear.transfer_functions(params)
    char = linear.characteristic_polynomial(params, jnp.array(linear.PAPER_GAINS))
    t, v, theta = linear.step_response(params, duration=10.0)
    doc = {
        "schema": "twipjax.linear_analysis",
        "version": 1,
        "robot": params._asdict(),
        "gains": list(linear.PAPER_GAINS),
        "coefficients": linear.coefficients(params)._asdict(),
        "paper_coefficients": linear.paper_coefficients(params)._asdict(),
        "transfer_functions": {k: {"num": tf.num, "den": tf.den} for k, tf in tfs.items()},
        "closed_loop_poles": [[float(z.real), float(z.imag)] for z in np.roots(np.asarray(char))],
        "stable_with_paper_gains": bool(linear.is_stabilizing(linear.PAPER_GAINS, params)),
        "velocity_undershoot_mps": float(jnp.min(v)),
        "max_forward_lean_deg": float(jnp.degrees(jnp.max(theta))),
        "sign_pattern_samples": SIGN_PATTERN_SAMPLES,
        "sign_patterns": sign_pattern_table(params),
        "provenance": provenance(),
    }
    doc = jax.tree.map(lambda x: np.asarray(x).tolist() if hasattr(x, "shape") else x, doc)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out / "linear_analysis.json", doc)
    if not args.no_figures:
        plot_step_response(params, args.out / "fig3_step_response.png")
    stable = [r["signs"] for r in doc["sign_patterns"] if r["fraction_stable"] > 0]
    print(f"closed-loop poles: {doc['closed_loop_poles']}")
    print(f"velocity undershoot {doc['velocity_undershoot_mps']:.3f} m/s; sign patterns that can "
          f"be stable: {stable}")
    print(f"wrote {args.out}/linear_analysis.json"
          + ("" if args.no_figures else " and fig3_step_response.png"))
    if args.check is not None:
        check(args.out / "linear_analysis.json", args.check)


if __name__ == "__main__":
    main()
