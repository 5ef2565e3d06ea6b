"""Variance and bias of the tuning gradient estimators at the paper's point, by horizon and window.

    python experiments/gradient_diagnostic.py --out DIR [--quick] [--horizons 250,500,1000,2000]
        [--windows 10,50,200,1000] [--examples N] [--reference-pairs M] [--plant full]

At the paper's proposed controller (the tuning benchmark's n = 6 parameterisation,
``tuning.flatten`` of ``tuning.PAPER_FIELDS``; float32 as the benchmark) and on the benchmark's
loss and training distribution, for each horizon H (periods of 1 ms, the loss's masked horizon in
one compiled rollout of max(H) periods) it measures, per example, the gradient estimate of:

* ``pathwise``: the smooth loss's full-horizon gradient (limiter T = 0.05, friction 0.01: the
  benchmark's pathwise setting);
* ``window_K``: windowed backpropagation (``tuning.Truncation``: windows of K periods, the LQR
  terminal value ``tuning.value_matrix``), for each K; ``window_K_novalue``: the same without the
  value (the largest K below H only);
* ``adaptive``: cuts at stick/slip switches with the value, no windows; ``adaptive_window_K``:
  both (K the median window);
* ``first_order``: the smooth gradient at x + σε (σ = 0.1, unconstrained units), one ε per
  example;
* ``zeroth_order``: the antithetic pair (F(x + σε) − F(x − σε)) ε / 2σ of the *exact* loss, one
  pair per example;
* ``pathwise_cold`` / ``window_K_cold`` (H = max only): the same at the annealing's end point
  (T = 0.01, friction 0.005).

The **reference** at each H is the zeroth-order estimate of the exact loss's Gaussian smoothing
∇F_σ with ``M`` antithetic pairs on their own examples (its standard error ``se_ref`` is
reported). For an estimator with N per-example samples g_i (mean ḡ, per-sample covariance trace
``variance``): ``raw_error = ‖ḡ − g_ref‖``; ``noise_floor = √(variance / N + se_ref²)``;
``bias = √max(raw_error² − noise_floor², 0)`` (the debiased estimate of ‖E g − ∇F_σ‖); and
``mse_batch8 = bias² + variance / 8``, the error of a step's 8-example batch mean. ``DIR/
gradient_diagnostic.json`` (schema ``twipjax.gradient_diagnostic``, provenance) and
``DIR/gradient_diagnostic.png``; a partial file ``DIR/partial.json`` is written after every
configuration and reused on a rerun with the same configuration (resume).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
from _common import f32, provenance  # noqa: E402

from twipjax.control.controller import paper_controller  # noqa: E402
from twipjax.dynamics.params import paper_robot  # noqa: E402
from twipjax.jsonio import atomic_write_json, read_json  # noqa: E402
from twipjax.optimize import tuning as tu  # noqa: E402

SCHEMA = "twipjax.gradient_diagnostic"
VERSION = 1
SMOOTH = (0.05, 0.01)  # the benchmark's pathwise temperatures (limiter, friction)
COLD = (0.01, 0.005)  # the annealing's end point


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="seconds on the CPU (tests)")
    ap.add_argument("--horizons", default=None, help="comma-separated periods")
    ap.add_argument("--windows", default=None, help="comma-separated window lengths K (periods)")
    ap.add_argument("--examples", type=int, default=None, help="per-example samples N")
    ap.add_argument("--reference-pairs", type=int, default=None, help="reference pairs M")
    ap.add_argument("--sigma", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=32, help="examples per compiled call")
    ap.add_argument("--plant", default="full", choices=("full", "longitudinal"))
    args = ap.parse_args(argv)
    q = args.quick
    defaults = dict(horizons="40,80" if q else "250,500,1000,2000",
                    windows="10,40" if q else "10,50,200,1000", examples=4 if q else 64,
                    reference_pairs=8 if q else 1024)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    try:
        args.horizons = sorted({int(h) for h in str(args.horizons).split(",")})
        args.windows = sorted({int(k) for k in str(args.windows).split(",")})
    except ValueError:
        ap.error("--horizons and --windows: comma-separated integers")
    if min(args.horizons) <= 0 or min(args.windows) <= 0:
        ap.error("--horizons and --windows must be positive")
    if args.examples < 2 or args.reference_pairs < 2 or args.chunk <= 0:
        ap.error("--examples and --reference-pairs must be >= 2, --chunk positive")
    if args.examples % min(args.chunk, args.examples) or args.reference_pairs % min(
            args.chunk, args.reference_pairs):
        ap.error("--examples and --reference-pairs must be multiples of --chunk (or below it)")
    if not args.sigma > 0:
        ap.error("--sigma must be positive")
    return args


def configurations(args):
    """``[(name, horizon, window, contact_switch, value_on, temperatures, sigma_on)]``."""
    out = []
    hmax = max(args.horizons)
    for h in args.horizons:
        ks = [k for k in args.windows if k < h]
        out.append(("pathwise", h, 0, False, 0.0, SMOOTH, False))
        for k in ks:
            out.append((f"window_{k}", h, k, False, 1.0, SMOOTH, False))
        if ks:
            out.append((f"window_{ks[-1]}_novalue", h, ks[-1], False, 0.0, SMOOTH, False))
        out.append(("adaptive", h, 0, True, 1.0, SMOOTH, False))
        if ks:
            kmid = ks[len(ks) // 2]
            out.append((f"adaptive_window_{kmid}", h, kmid, True, 1.0, SMOOTH, False))
        out.append(("first_order", h, 0, False, 0.0, SMOOTH, True))
        out.append(("zeroth_order", h, 0, False, 0.0, (0.0, 0.0), True))
        if h == hmax:
            out.append(("pathwise_cold", h, 0, False, 0.0, COLD, False))
            if ks:
                out.append((f"window_{ks[len(ks) // 2]}_cold", h, ks[len(ks) // 2], False, 1.0,
                            COLD, False))
    return out


def main(argv=None):
    args = parse(sys.argv[1:] if argv is None else argv)
    jax.config.update("jax_enable_x64", False)
    robot = paper_robot()
    dist, yaw = tu.training_distribution(args.plant)
    base = f32(paper_controller("proposed", model=robot, estimator_gradients=0.0))
    u0 = f32(tu.from_controller(base))
    fields = tu.PAPER_FIELDS
    x0 = jnp.asarray(tu.flatten(u0, fields), jnp.float32)
    n = x0.size
    steps = max(args.horizons)
    p_bar = jnp.asarray(tu.value_matrix(robot), jnp.float32)

    def to_u(x):
        return tu.unflatten(x, fields, u0)

    def one_grad(x, i, horizon, window, switch, value_on, temp, ftemp):
        tr = tu.Truncation(window=window, contact_switch=switch, value=p_bar * value_on)
        loss, g = jax.value_and_grad(lambda v: tu.example_loss(
            i, to_u(v), base, args.seed, dist, robot, steps, horizon, temp, ftemp, fields=fields,
            plant=args.plant, yaw_rate_ref=yaw, truncation=tr))(x)
        return loss, g

    def one_exact(x, i, horizon):
        return tu.example_loss(i, to_u(x), base, args.seed, dist, robot, steps, horizon, 0.0, 0.0,
                               fields=fields, plant=args.plant, yaw_rate_ref=yaw)

    grads = jax.jit(jax.vmap(one_grad, in_axes=(0, 0) + (None,) * 6))
    exact = jax.jit(jax.vmap(one_exact, in_axes=(0, 0, None)))

    config = {k: v for k, v in vars(args).items() if k not in ("out",)}
    config.update(steps=steps, smooth=SMOOTH, cold=COLD, n_params=n)
    digest = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()
    args.out.mkdir(parents=True, exist_ok=True)
    partial_path = args.out / "partial.json"
    done = {}
    if partial_path.exists():
        part = read_json(partial_path)
        if part.get("config_hash") == digest:
            done = part["results"]
    key = jax.random.PRNGKey(args.seed)
    chunk = min(args.chunk, args.examples)
    rchunk = min(args.chunk, args.reference_pairs)
    n_ex, m_ref = args.examples, args.reference_pairs
    # the per-example estimators' examples and ε; the reference's on examples of their own
    eps_ex = np.asarray(jax.random.normal(jax.random.fold_in(key, 1), (n_ex, n)), np.float32)
    eps_ref = np.asarray(jax.random.normal(jax.random.fold_in(key, 2), (m_ref, n)), np.float32)
    idx_ex = np.arange(n_ex, dtype=np.int32)
    idx_ref = np.arange(10_000, 10_000 + m_ref, dtype=np.int32)
    sigma = args.sigma
    t0 = time.perf_counter()
    cfgs = configurations(args)
    work = [("reference", h) for h in args.horizons] + [(c[0], c[1]) for c in cfgs]
    bar = tqdm(total=len(work), desc="diagnostic", unit="config")

    def save():
        atomic_write_json(partial_path, {"schema": SCHEMA + ".partial", "config_hash": digest,
                                         "results": done})

    for h in args.horizons:
        name = f"reference@{h}"
        if name not in done:
            vp, vm = [], []
            for a in range(0, m_ref, rchunk):
                e = eps_ref[a:a + rchunk]
                i = jnp.asarray(idx_ref[a:a + rchunk])
                vp.append(np.asarray(exact(jnp.asarray(x0 + sigma * e), i, h)))
                vm.append(np.asarray(exact(jnp.asarray(x0 - sigma * e), i, h)))
            done[name] = {"plus": np.concatenate(vp).astype(float).tolist(),
                          "minus": np.concatenate(vm).astype(float).tolist()}
            save()
        bar.update(1)
    for cname, h, window, switch, value_on, (temp, ftemp), sigma_on in cfgs:
        name = f"{cname}@{h}"
        if name not in done:
            samples = []
            for a in range(0, n_ex, chunk):
                e = eps_ex[a:a + chunk]
                i = jnp.asarray(idx_ex[a:a + chunk])
                if cname == "zeroth_order":
                    fp = np.asarray(exact(jnp.asarray(x0 + sigma * e), i, h))
                    fm = np.asarray(exact(jnp.asarray(x0 - sigma * e), i, h))
                    samples.append(((fp - fm) / (2 * sigma))[:, None] * e)
                else:
                    pts = x0 + (sigma * e if sigma_on else 0.0 * e)
                    _, g = grads(jnp.asarray(pts), i, h, window, switch, value_on, temp, ftemp)
                    samples.append(np.asarray(g))
            s = np.concatenate(samples).astype(float)
            ok = np.all(np.isfinite(s), axis=1)
            done[name] = {"samples": s[ok].tolist(), "dropped": int((~ok).sum()),
                          "examples": int(len(s)),
                          "estimator": cname, "horizon": h, "window": window,
                          "contact_switch": switch, "value": bool(value_on),
                          "temperature": temp, "friction_temperature": ftemp}
            save()
        bar.update(1)
        bar.set_postfix(config=name)
    bar.close()
    refs = {h: reference_stats(np.asarray(done[f"reference@{h}"]["plus"]),
                               np.asarray(done[f"reference@{h}"]["minus"]), eps_ref, sigma)
            for h in args.horizons}
    rows = []
    for cname, h, *_ in cfgs:
        d = done[f"{cname}@{h}"]
        ref = refs[h]
        s = np.asarray(d["samples"], float)
        g_ref = np.asarray(ref["mean"])
        g_smooth = np.asarray(ref["mean_without_fall_jumps"])
        m = s.mean(0)
        var = float(np.sum(np.var(s, axis=0, ddof=1))) if len(s) > 1 else float("nan")
        raw = float(np.linalg.norm(m - g_ref))
        floor = float(np.sqrt(var / len(s) + ref["se"] ** 2))
        bias = float(np.sqrt(max(raw ** 2 - floor ** 2, 0.0)))
        cos = float(m @ g_ref / max(np.linalg.norm(m) * np.linalg.norm(g_ref), 1e-30))
        raw_s = float(np.linalg.norm(m - g_smooth))
        floor_s = float(np.sqrt(var / len(s) + ref["se_without_fall_jumps"] ** 2))
        bias_s = float(np.sqrt(max(raw_s ** 2 - floor_s ** 2, 0.0)))
        cos_s = float(m @ g_smooth / max(np.linalg.norm(m) * np.linalg.norm(g_smooth), 1e-30))
        rows.append({"estimator": cname, "horizon": h, "window": d["window"],
                     "contact_switch": d["contact_switch"], "value": d["value"],
                     "temperature": d["temperature"],
                     "friction_temperature": d["friction_temperature"], "samples": len(s),
                     "dropped": d["dropped"], "mean": m.tolist(), "variance": var,
                     "raw_error": raw, "noise_floor": floor, "bias": bias,
                     "relative_bias": bias / max(float(np.linalg.norm(g_ref)), 1e-30),
                     "cosine_to_reference": cos, "mse_batch8": bias ** 2 + var / 8,
                     "bias_without_fall_jumps": bias_s,
                     "relative_bias_without_fall_jumps": bias_s / max(
                         float(np.linalg.norm(g_smooth)), 1e-30),
                     "cosine_without_fall_jumps": cos_s})
    refs = [{"horizon": h, **refs[h]} for h in args.horizons]
    result = {"schema": SCHEMA, "version": VERSION, "config": config, "config_hash": digest,
              "device": f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}",
              "provenance": provenance(), "wall_s": time.perf_counter() - t0,
              "reference": refs, "rows": rows,
              "definitions": {
                  "variance": "trace of the per-example sample covariance of the estimate",
                  "bias": "sqrt(max(|mean - g_ref|^2 - variance/N - se_ref^2, 0))",
                  "reference": "antithetic zeroth-order estimate of the exact loss's Gaussian "
                               "smoothing gradient (sigma in unconstrained units)",
                  "mse_batch8": "bias^2 + variance/8: the error of an 8-example batch mean"}}
    atomic_write_json(args.out / "gradient_diagnostic.json", result)
    plot(args.out / "gradient_diagnostic.png", result)
    for r in rows:
        print(f"H={r['horizon']:5d} {r['estimator']:24s} var {r['variance']:.3g}  bias "
              f"{r['bias']:.3g} (rel {r['relative_bias']:.2f})  cos {r['cosine_to_reference']:+.2f}"
              f"  mse8 {r['mse_batch8']:.3g}  no-jump rel bias "
              f"{r['relative_bias_without_fall_jumps']:.2f} cos "
              f"{r['cosine_without_fall_jumps']:+.2f}  dropped {r['dropped']}")
    for r in refs:
        print(f"reference H={r['horizon']}: |g| {r['norm']:.3g} ± {r['se']:.2g}; fall-jump pairs "
              f"{r['fall_jump_pairs']}/{r['pairs']} carry |g_jump| {r['norm_fall_jumps']:.3g}, the "
              f"rest {r['norm_without_fall_jumps']:.3g} ± {r['se_without_fall_jumps']:.2g}")
    print(f"wrote {args.out}/gradient_diagnostic.json")


FALL_LOSS = 0.1
"""A rollout whose exact loss exceeds this fell or nearly fell: the fall barrier (w_fall
softplus((|θ| − 40°)/2°)², about 2.5 a period once past 50°) dominates it; an upright run's loss is
of order 0.005."""


def reference_stats(plus, minus, eps, sigma):
    """The reference's mean, standard error and its split into the antithetic pairs where exactly
    one side fell (a *fall jump*: the exact loss's discontinuity, invisible to a pathwise
    gradient) and the rest."""
    ok = np.isfinite(plus) & np.isfinite(minus)
    per_pair = ((plus - minus) / (2 * sigma))[:, None] * eps
    fell_p, fell_m = plus > FALL_LOSS, minus > FALL_LOSS
    jump = ok & (fell_p != fell_m)
    rest = ok & ~jump
    m = int(ok.sum())

    def mean_se(mask):
        s = np.where(mask[:, None], per_pair, 0.0)
        mean = s.sum(0) / m  # the pairs' share of the whole mean (over all pairs)
        se = float(np.sqrt(np.sum(np.var(s[ok], axis=0, ddof=1)) / m))
        return mean, se

    g, se = mean_se(ok)
    g_jump, se_jump = mean_se(jump)
    g_rest, se_rest = mean_se(rest)
    return {"pairs": m, "dropped": int((~ok).sum()), "mean": g.tolist(), "se": se,
            "norm": float(np.linalg.norm(g)),
            "fall_pairs": int((ok & (fell_p | fell_m)).sum()), "fall_jump_pairs": int(jump.sum()),
            "mean_fall_jumps": g_jump.tolist(), "norm_fall_jumps": float(np.linalg.norm(g_jump)),
            "se_fall_jumps": se_jump, "mean_without_fall_jumps": g_rest.tolist(),
            "norm_without_fall_jumps": float(np.linalg.norm(g_rest)),
            "se_without_fall_jumps": se_rest,
            "mean_exact_loss": float(np.mean(np.concatenate([plus[ok], minus[ok]])))}


def plot(path, result):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    names = []
    for r in rows:
        if r["estimator"] not in names and not r["estimator"].endswith("_cold"):
            names.append(r["estimator"])
    fig, axes = plt.subplots(1, 4, figsize=(20, 4.4))
    ref = {r["horizon"]: r for r in result["reference"]}
    cmap = plt.get_cmap("tab20")
    for i, name in enumerate(names):
        rs = sorted((r for r in rows if r["estimator"] == name), key=lambda r: r["horizon"])
        hs = [r["horizon"] for r in rs]
        kw = dict(ls="--" if name in ("zeroth_order", "first_order") else "-",
                  marker="osD^v<>ph*xP"[i % 11], color=cmap(i % 20), label=name)
        axes[0].plot(hs, [r["variance"] for r in rs], **kw)
        axes[1].plot(hs, [max(r["relative_bias"], 1e-3) for r in rs], **kw)
        axes[2].plot(hs, [r["mse_batch8"] / ref[h]["norm"] ** 2 for r, h in zip(rs, hs)], **kw)
    axes[0].set(xscale="log", yscale="log", xlabel="horizon H (periods)",
                ylabel="per-example variance (trace)", title="variance")
    axes[1].set(xscale="log", yscale="log", xlabel="horizon H (periods)",
                ylabel="bias / |reference| (floor 1e-3)",
                title="bias against the exact loss's smoothed gradient")
    axes[2].set(xscale="log", yscale="log", xlabel="horizon H (periods)",
                ylabel="(bias² + var/8) / |reference|²", title="error of an 8-example step")
    refs = sorted(result["reference"], key=lambda r: r["horizon"])
    hs = [r["horizon"] for r in refs]
    axes[3].errorbar(hs, [r["norm"] for r in refs], yerr=[r["se"] for r in refs], marker="o",
                     capsize=3, label="|reference| (all pairs)")
    axes[3].errorbar(hs, [r["norm_fall_jumps"] for r in refs],
                     yerr=[r["se_fall_jumps"] for r in refs], marker="s", capsize=3,
                     label="share of the fall-jump pairs")
    axes[3].errorbar(hs, [r["norm_without_fall_jumps"] for r in refs],
                     yerr=[r["se_without_fall_jumps"] for r in refs], marker="^", capsize=3,
                     label="share of the other pairs")
    for r in refs:
        axes[3].annotate(f"{r['fall_jump_pairs']}/{r['pairs']}", (r["horizon"], r["norm"]),
                         fontsize=7, textcoords="offset points", xytext=(4, 4))
    axes[3].set(xscale="log", yscale="log", xlabel="horizon H (periods)", ylabel="norm",
                title="the reference gradient: pairs with one fall")
    axes[3].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[2].legend(fontsize=6)
    fig.suptitle("Gradient estimators at the paper's point (n = 6)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
