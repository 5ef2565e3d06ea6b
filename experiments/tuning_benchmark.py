"""A fair tuning benchmark: gradient estimators against the strongest gradient-free tuners (issue 17).

    python experiments/tuning_benchmark.py --out DIR [--quick] [--sizes 6,51,321,501] [--seeds 5]
        [--methods M1,M2,...] [--methods-for N=M1,M2 ...] [--budget-env-steps E] [--budget-s W]
        [--window K] [--recipe-batch 32] [--plant full|longitudinal] [--summarise-only]
        [--coordinator HOST:PORT --num-processes N --process-id I]

Every method tunes the proposed controller from the paper's values, in the same process on the
same device, on the same loss (``tuning.batch_loss``: the full plant by default, with its
training distribution: the ice under one wheel in half the examples and a yaw-rate step U(−1, 1)
rad/s at t_step, as ``tune.py --plant full``), for the same env-step budget ``E`` per run
(compile excluded from every wall time: every jitted function is warmed up before the first
run). Sizes: the paper's
6 parameters (gains, η*, α) and gain schedules of 2×5 (51) and 10×10 (501) knots
(``schedule.uniform_schedule`` of the paper's law, so every method starts at the paper's
controller; ``tuning.flatten``'s n = 5·S·M + 1). Methods (family):

* ``pathwise`` (gradient): the smooth loss's gradient (limiter T = 0.05, friction 0.01) at the
  point, over R rows of B examples each, Adam;
* ``zeroth_order`` (gradient): antithetic randomized smoothing of the *exact* loss, σ, R rows,
  Adam (:mod:`twipjax.optimize.gradient_estimators`);
* ``alpha_order`` (gradient): Suh et al.'s blend of the first-order (smooth, at the same R
  perturbed points) and zeroth-order estimates (2R rollouts); α is logged every step;
* ``inverse_variance`` (gradient): the per-step inverse-variance blend of the same two estimates
  (``gradient_estimators.inverse_variance_blend``), annealed;
* ``tune_recipe`` (gradient): ``tune.py``'s own recipe: the pathwise gradient at the point over
  ``--recipe-batch`` examples (32), the limiter temperature annealed 0.1 -> 0.01 and the
  friction's 0.02 -> 0.005 over the budget (``gradient_estimators.anneal``), Adam, clipping;
* ``windowed`` (gradient): ``pathwise`` (R rows of B examples at the point) on the same anneal,
  with windowed backpropagation (``tuning.Truncation``: windows of ``--window`` K periods, the
  LQR terminal value ``tuning.value_matrix``);
* ``windowed_adaptive`` (gradient): ``windowed`` plus cuts at every stick/slip switch;
* ``guided_es`` (es): evosax GuidedES with the pathwise gradient at its mean as the surrogate;
* ``pycma_ipop`` (es): pycma CMA-ES, default population 4 + ⌊3 ln n⌋, IPOP restarts, exact loss;
* ``evosax_cma``, ``evosax_sep_cma``, ``evosax_openes`` (es): evosax CMA-ES, sep-CMA-ES
  (diagonal covariance) and OpenES on the exact loss, population P (default: 4 + ⌊3 ln n⌋
  rounded up to a multiple of R).

``pycma_ipop`` and ``evosax_cma`` are skipped above 300 parameters (a full covariance is
impractical there). Size 321 is the learned residual law (``twipjax.control.residual``).

**Budget**: ``--budget-env-steps`` E per run (the run stops at the first iteration that reaches
it; ``--budget-s`` caps the wall time as well), evaluated on held-out examples every E /
(evals − 1) env-steps; the anneal's fraction is the env-steps spent over E.

The ES methods evaluate each population on one example batch (common random numbers); a
population larger than R is evaluated R rows at a time (pycma's last chunk is padded: its padded
rows are not counted as env-steps but their wall time is). **Env-steps**: a forward rollout of H
periods counts H, a gradient (one forward and one backward pass) 2H
(``gradient_estimators.env_steps``). **Held-out**: the exact loss (T = 0) on fixed examples of a
different seed (the same for every run), evaluated at about ``--evals`` points of each run (not
timed, not counted), and survival (``monte_carlo.run_chunk``, the same examples with a zero
yaw-rate reference) at the end of the budget. Per-run results are written atomically to
``DIR/runs/`` and reused on a rerun (resume); the final ``DIR/tuning.json`` holds the target
(max(0.5 × the paper controller's held-out exact loss, the best method's median best held-out
loss)), every run in the issue's schema, the curves and the checks, and ``DIR/*.png`` the figures.
Each run's iterates are a function of its seed; where a run stops depends on the wall clock.

Across processes and hosts (``experiments/_multiprocess.py``: the three flags, or a detected
SLURM / Open MPI / Kubernetes job): every evaluation of R rows (the gradient estimators' rows of
B examples, an ES population's rows, the held-out loss) is cut into N contiguous blocks
(``twipjax.optimize.multiprocess.row_block``); each process evaluates its block and the blocks are
gathered in process order (``process_allgather``), so every process holds the R rows one process
would have computed and takes the same step; the mean over the rows (the gradient's global mean
over the example batch) and the population's ranking are computed from them in the same order.
On XLA:CPU a row's value does not depend on how many rows share its call, so the iterates are
bit-identical to one process's (tests/test_multiprocess.py: 2 processes, pathwise and guided_es;
pycma's seed 0 means "from the clock", so pycma_ipop's seed-0 runs differ between any two runs).
A backend where a row's last bits depended on the call's row count would make the iterates agree
to float32 rounding instead. The wall time of an iteration is the slowest process's, so every
process stops and evaluates at the same iterations. DIR must be one shared filesystem; process
0 writes every file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
import _multiprocess as mpr  # noqa: E402
from _common import f32, provenance  # noqa: E402

from twipjax.control.controller import paper_controller  # noqa: E402
from twipjax.dynamics.params import paper_robot  # noqa: E402
from twipjax.jsonio import atomic_write_json, read_json  # noqa: E402
from twipjax.optimize import evolution as evo  # noqa: E402
from twipjax.optimize import gradient_estimators as ge  # noqa: E402
from twipjax.optimize import monte_carlo as mc  # noqa: E402
from twipjax.optimize import tuning as tu  # noqa: E402
from twipjax.optimize.multiprocess import block_rows, row_block  # noqa: E402

SCHEMA = "twipjax.tuning_benchmark"
VERSION = 1
RUN_SCHEMA = "twipjax.tuning_benchmark_run"
FAMILY = {"pathwise": "gradient", "zeroth_order": "gradient", "alpha_order": "gradient",
          "inverse_variance": "gradient", "tune_recipe": "gradient", "windowed": "gradient",
          "windowed_adaptive": "gradient",
          "guided_es": "es", "pycma_ipop": "es", "evosax_cma": "es", "evosax_sep_cma": "es",
          "evosax_openes": "es"}
METHODS = tuple(FAMILY)
ANNEALED = ("tune_recipe", "windowed", "windowed_adaptive", "inverse_variance")
"""Methods on tune.py's temperature anneal (limiter 0.1 -> 0.01, friction 0.02 -> 0.005, over
the env-step budget); the others keep SMOOTH_T, SMOOTH_FRICTION_T."""
RECIPE_BATCH = ("tune_recipe",)
"""Methods taking tune.py's step: the pathwise gradient at x over ``--recipe-batch`` examples
(the windowed methods take one call of R rows of B examples, as ``pathwise``)."""
FULL_COVARIANCE = ("pycma_ipop", "evosax_cma")
"""Skipped above FULL_COVARIANCE_MAX_N parameters: their n x n covariance is impractical there
(the issue's rule; sep-CMA-ES and OpenES are the ES baselines at those sizes)."""
FULL_COVARIANCE_MAX_N = 300
SCHEDULE_SHAPES = {6: None, 51: (2, 5), 321: "residual", 501: (10, 10)}
"""n_params -> (speed knots, friction knots) of the gain schedule; 6: the constant law; 321: the
learned residual law (``twipjax.control.residual.RESIDUAL``: the paper's law plus an MLP of 321
weights, starting at exactly the paper's law)."""
HELDOUT_SEED = 10_000
NONFINITE_LOSS = 1e9
"""Recorded for a held-out loss that is not finite (a diverged rollout; JSON has no inf)."""
SMOOTH_T, SMOOTH_FRICTION_T = 0.05, 0.01


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="seconds on the CPU (tests)")
    ap.add_argument("--sizes", default=None, help="comma-separated n_params from 6, 51, 501")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per method and size (default 5)")
    ap.add_argument("--methods", default=None, help=f"comma-separated, from {','.join(METHODS)}")
    ap.add_argument("--plant", default="full", choices=("full", "longitudinal"))
    ap.add_argument("--budget-s", type=float, default=None, help="wall-time cap per run (s)")
    ap.add_argument("--budget-env-steps", type=float, default=None,
                    help="env-step budget per run (the primary budget)")
    ap.add_argument("--window", type=int, default=None, help="windowed methods' K (periods)")
    ap.add_argument("--recipe-batch", type=int, default=32,
                    help="examples per step of tune_recipe and the windowed methods")
    ap.add_argument("--methods-for", action="append", default=[], metavar="N=M1,M2",
                    help="the methods of size N (overrides --methods there; repeatable)")
    ap.add_argument("--horizon", type=int, default=None, help="periods per rollout (1 ms each)")
    ap.add_argument("--batch", type=int, default=None, help="examples per rollout row (B)")
    ap.add_argument("--rows", type=int, default=None,
                    help="rows per evaluation call (R): the gradient estimators' sample count")
    ap.add_argument("--popsize", type=int, default=None, help="evosax population (a multiple of R)")
    ap.add_argument("--heldout-calls", type=int, default=None,
                    help="held-out examples = calls x R x B")
    ap.add_argument("--evals", type=int, default=None, help="held-out evaluations per run")
    ap.add_argument("--sigma", type=float, default=0.1, help="smoothing / ES scale (unconstrained)")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam learning rate")
    ap.add_argument("--max-iterations", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--summarise-only", action="store_true",
                    help="write DIR/tuning.json and the figures from the finished runs in "
                         "DIR/runs of this configuration (made elsewhere, e.g. on a GPU); run "
                         "nothing")
    mpr.add_arguments(ap)
    args = ap.parse_args(argv)
    mpr.validate(ap, args)
    args.cluster = mpr.start(args)  # before anything touches a JAX backend
    gpu = jax.default_backend() == "gpu"
    q = args.quick
    defaults = dict(sizes="6" if q else "6,51,321,501", seeds=1 if q else 5,
                    methods="pathwise,alpha_order,pycma_ipop" if q else ",".join(METHODS),
                    budget_s=1.0 if q else 3600.0, horizon=300 if q else 2000,
                    budget_env_steps=2e4 if q else (2e9 if gpu else 2e6),
                    window=50 if q else 200,
                    batch=2 if q else (8 if gpu else 4), rows=4 if q else (256 if gpu else 4),
                    heldout_calls=1 if q else (2 if gpu else 2), evals=3 if q else 6)
    for k, v in defaults.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    try:
        args.sizes = [int(s) for s in str(args.sizes).split(",")]
    except ValueError:
        ap.error(f"--sizes: integers, got {args.sizes!r}")
    args.methods = [m for m in str(args.methods).split(",") if m]
    bad = [s for s in args.sizes if s not in SCHEDULE_SHAPES]
    if bad:
        ap.error(f"--sizes: each one of {sorted(SCHEDULE_SHAPES)}, got {bad}")
    bad = [m for m in args.methods if m not in FAMILY]
    if bad or not args.methods:
        ap.error(f"--methods: from {METHODS}, got {bad or args.methods}")
    per_size = {}
    for spec in args.methods_for:
        n, _, ms = spec.partition("=")
        try:
            n = int(n)
        except ValueError:
            ap.error(f"--methods-for: N=M1,M2 with N an integer, got {spec!r}")
        ms = [m for m in ms.split(",") if m]
        bad = [m for m in ms if m not in FAMILY]
        if n not in SCHEDULE_SHAPES or bad or not ms:
            ap.error(f"--methods-for {spec!r}: N from {sorted(SCHEDULE_SHAPES)}, methods from "
                     f"{METHODS}")
        per_size[n] = ms
    args.size_methods = {n: [m for m in per_size.get(n, args.methods)
                             if not (m in FULL_COVARIANCE and n > FULL_COVARIANCE_MAX_N)]
                         for n in args.sizes}
    for k in ("seeds", "horizon", "batch", "rows", "heldout_calls", "evals", "window",
              "recipe_batch"):
        if getattr(args, k) <= 0:
            ap.error(f"--{k.replace('_', '-')} must be positive")
    if args.popsize is not None and (args.popsize <= 0 or args.popsize % args.rows):
        ap.error("--popsize must be a positive multiple of --rows")
    if args.rows % 2:
        ap.error("--rows must be even")
    if not (args.budget_s > 0 and args.budget_env_steps > 0 and args.sigma > 0 and args.lr > 0):
        ap.error("--budget-s, --budget-env-steps, --sigma and --lr must be positive")
    return args


def popsize_of(args, n):
    """``--popsize``, else pycma's default 4 + ⌊3 ln n⌋ rounded up to a multiple of R."""
    if args.popsize is not None:
        return args.popsize
    r = args.rows
    return r * math.ceil(evo.default_popsize(n) / r)


class Problem:
    """One size's jitted evaluators: exact forward and smooth value-and-gradient of R rows."""

    def __init__(self, n_params, args, robot, dist, yaw, cluster=mpr.Cluster()):
        shape = SCHEDULE_SHAPES[n_params]
        fields, plant = tu.PAPER_FIELDS, args.plant
        h = args.horizon
        self.p_bar = jnp.asarray(tu.value_matrix(robot), jnp.float32)
        if shape == "residual":  # a Controller: its own unconstrained coordinates, raveled
            from jax.flatten_util import ravel_pytree

            from twipjax.control.residual import residual_controller, residual_params

            law = residual_controller(residual_params(paper_controller(
                "proposed", model=robot, estimator_gradients=0.0)))
            law = law.replace(params=f32(law.params))
            self.base = law
            x0, unravel = ravel_pytree(law.unconstrain(law.params))

            def to_u(x):
                return unravel(x)

            def flat(g):
                return ravel_pytree(g)[0]
        else:
            base = paper_controller("proposed", model=robot, estimator_gradients=0.0)
            if shape is not None:
                from twipjax.control.schedule import uniform_schedule

                base = base._replace(schedule=uniform_schedule(base, *shape))
            self.base = f32(base)
            self.u0 = f32(tu.from_controller(base))
            x0 = tu.flatten(self.u0, fields)

            def to_u(x):
                return tu.unflatten(x, fields, self.u0)

            def flat(g):
                return _flat(g, fields)
        self.x0 = np.asarray(x0, np.float32)
        if self.x0.size != n_params:
            raise ValueError(f"size {n_params}: the parameterisation has {self.x0.size} numbers")
        self.n = n_params

        def exact_row(x, idx, seed):
            return tu.batch_loss(to_u(x), idx, self.base, seed, dist, robot, h, h, 0.0, 0.0,
                                 fields=fields, plant=plant, yaw_rate_ref=yaw)

        def smooth_row(x, idx, seed, temperature, friction_t, window, switch, value_on):
            tr = tu.Truncation(window=window, contact_switch=switch, value=self.p_bar * value_on)
            loss, g, _ = tu.batch_value_and_grad(to_u(x), idx, self.base, seed, dist, robot, h, h,
                                                 temperature, friction_t, fields=fields,
                                                 plant=plant, yaw_rate_ref=yaw, truncation=tr)
            return loss, flat(g)

        self.forward = jax.jit(jax.vmap(exact_row, in_axes=(0, 0, None)))
        # temperatures and the truncation are traced: one compile serves every method
        self.gradient_fn = jax.jit(jax.vmap(smooth_row, in_axes=(0, 0) + (None,) * 6))
        self.gradient = self.with_settings()

        def leading_axis(tree):
            # a leading controller axis; the untuned fields stay host arrays (run_chunk reads dt)
            return jax.tree.map(lambda a: np.asarray(a)[None] if isinstance(
                a, (np.ndarray, np.generic, float, int)) else a[None], tree)

        if shape == "residual":
            host_law = self.base.replace(params=jax.tree.map(np.asarray, self.base.params))

            def controllers(x):
                return host_law.replace(params=leading_axis(host_law.constrain(
                    to_u(x), host_law.params)))
        else:
            host_base = jax.tree.map(np.asarray, self.base)

            def controllers(x):
                return leading_axis(tu.to_controller(to_u(x), host_base, fields)._replace(
                    temperature=0.0))

        self.survival_fn = jax.jit(lambda x, idx: mc.run_chunk(
            idx, HELDOUT_SEED, dist, robot, controllers(x), plant, duration=h * 1e-3)[1])
        self.args = args
        self.es_cache = {}
        self.cluster = cluster

    def with_settings(self, temperature=SMOOTH_T, friction_t=SMOOTH_FRICTION_T, window=0,
                      switch=False, value=False):
        """``gradient(X, idx, seed)`` at these temperatures and truncation (all traced)."""
        settings = (jnp.float32(temperature), jnp.float32(friction_t), jnp.int32(window),
                    jnp.bool_(switch), jnp.float32(1.0 if value else 0.0))
        return lambda X, idx, seed: self.gradient_fn(X, idx, seed, *settings)

    def rows(self, fn, X, idx, seed):
        """``fn(X, idx, seed)`` over R rows; across N processes each evaluates its block of rows
        (padded to ``⌈R / N⌉`` with copies of a real row) and the blocks are gathered in order."""
        c = self.cluster
        if c.num_processes == 1:
            return fn(X, idx, seed)
        r = X.shape[0]
        block = block_rows(r, c.num_processes)
        start, _ = row_block(r, c.num_processes, c.process_id)
        sel = np.minimum(np.arange(start, start + block), r - 1)
        mine = fn(jnp.asarray(np.asarray(X)[sel]), jnp.asarray(np.asarray(idx)[sel]), seed)

        def gather(v):
            v = np.asarray(v)
            return jnp.asarray(c.allgather(v).reshape((-1,) + v.shape[1:])[:r])

        return jax.tree.map(gather, mine)

    def warm(self):
        # the shape each call of `rows` evaluates: R rows, or one process's block of them
        r, b = block_rows(self.args.rows, self.cluster.num_processes), self.args.batch
        X = jnp.broadcast_to(jnp.asarray(self.x0), (r, self.n))
        idx = jnp.zeros((r, b), jnp.int32)
        t0 = time.perf_counter()
        jax.block_until_ready(self.forward(X, idx, 0))
        t1 = time.perf_counter()
        jax.block_until_ready(self.gradient(X, idx, 0))
        t2 = time.perf_counter()
        jax.block_until_ready(self.survival_fn(jnp.asarray(self.x0), self.heldout_idx().ravel()))
        return {"forward_compile_s": t1 - t0, "gradient_compile_s": t2 - t1,
                "survival_compile_s": time.perf_counter() - t2}

    def heldout_idx(self):
        a = self.args
        return jnp.arange(a.heldout_calls * a.rows * a.batch, dtype=jnp.int32).reshape(
            a.heldout_calls, a.rows, a.batch)

    def heldout_loss(self, x):
        X = jnp.broadcast_to(jnp.asarray(x, jnp.float32), (self.args.rows, self.n))
        vals = [np.asarray(self.rows(self.forward, X, idx, HELDOUT_SEED))
                for idx in self.heldout_idx()]
        v = np.concatenate(vals)
        return float(np.mean(v)) if np.all(np.isfinite(v)) else NONFINITE_LOSS

    def survival(self, x):
        o = self.survival_fn(jnp.asarray(x, jnp.float32), self.heldout_idx().ravel())
        ok = ~np.asarray(o.fell)[:, 0] & ~np.asarray(o.diverged)[:, 0]
        return float(ok.mean())


def _flat(tree, fields):
    return jnp.concatenate([jnp.ravel(getattr(tree, tu.SLOTS[f])) for f in tu.TUNABLE
                            if f in fields])


def run_one(problem: Problem, method, seed, args):
    """One tuning run under the env-step budget (and the wall cap): ``(curve, final x, log)``."""
    r, b, h = args.rows, args.batch, args.horizon
    key = jax.random.PRNGKey(seed)
    x = jnp.asarray(problem.x0)
    counter = {"env": 0, "wall": 0.0, "it": 0}
    blended = method in ("alpha_order", "inverse_variance")
    curve, log = [], {"alpha": []} if blended else {}
    budget = args.budget_env_steps
    eval_every = budget / max(args.evals - 1, 1)
    next_eval = [0.0]
    example = [0]

    def batch_rows(rows, same=False):
        """(rows, B) example indices of the run's training stream (never the held-out seed)."""
        if same:
            idx = example[0] + jnp.arange(b, dtype=jnp.int32)
            example[0] += b
            return jnp.broadcast_to(idx, (rows, b))
        idx = example[0] + jnp.arange(rows * b, dtype=jnp.int32).reshape(rows, b)
        example[0] += rows * b
        return idx

    def record(point):
        curve.append({"iteration": counter["it"], "env_steps": counter["env"],
                      "wall_s": counter["wall"], "heldout_exact_loss": problem.heldout_loss(point)})

    def forward_rows(X, idx):
        v = problem.rows(problem.forward, jnp.asarray(X, jnp.float32), idx, seed)
        counter["env"] += ge.env_steps(ge.RolloutCount(forward=X.shape[0]), h, b)
        return v

    gradient_fn = [problem.gradient]

    def gradient_rows(X, idx):
        loss, g = problem.rows(gradient_fn[0], jnp.asarray(X, jnp.float32), idx, seed)
        counter["env"] += ge.env_steps(ge.RolloutCount(gradient=X.shape[0]), h, b)
        return loss, g

    def recipe_gradient():
        """The pathwise gradient at x over ``--recipe-batch`` examples (whole calls of R rows
        of B examples; the rows' mean)."""
        calls = max(1, math.ceil(args.recipe_batch / (r * b))) if method in RECIPE_BATCH else 1
        gs = []
        for _ in range(calls):
            _, g = gradient_rows(jnp.broadcast_to(x, (r, problem.n)), batch_rows(r))
            gs.append(np.asarray(g))
        g = np.concatenate(gs)
        ok = np.all(np.isfinite(g), axis=1)
        return jnp.asarray(g[ok].mean(0) if ok.any() else np.full(problem.n, np.nan), jnp.float32)

    def evaluate_population(pop):
        """Exact losses of a population on one example batch, R rows at a time (padded)."""
        pop = np.asarray(pop, np.float32)
        base_idx = batch_rows(1, same=True)[0]
        out = []
        for a in range(0, pop.shape[0], r):
            chunk = pop[a:a + r]
            real = chunk.shape[0]
            if real < r:
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], r - real, 0)])
            v = np.asarray(problem.rows(problem.forward, jnp.asarray(chunk),
                                        jnp.broadcast_to(base_idx, (r, b)), seed))
            counter["env"] += ge.env_steps(ge.RolloutCount(forward=real), h, b)
            out.append(v[:real])
        return np.concatenate(out)

    record(x)
    grad_kind = {"pathwise": "pathwise", "zeroth_order": "zeroth_order",
                 "alpha_order": "alpha_order", "inverse_variance": "inverse_variance",
                 "tune_recipe": "recipe", "windowed": "recipe",
                 "windowed_adaptive": "recipe"}.get(method)
    truncation = {"window": args.window if method.startswith("windowed") else 0,
                  "switch": method == "windowed_adaptive", "value": method.startswith("windowed")}
    if grad_kind:
        opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))
        opt_state = opt.init(x)
    elif method == "pycma_ipop":
        es = evo.pycma_ipop(np.asarray(x, float), args.sigma * 2, seed)
        state = es.init(None)
    else:
        # one evosax object per size and method (its ask/tell are jitted with it as a static
        # argument: a new object per run would recompile them inside the timed loop)
        es = problem.es_cache.get(method)
        if es is None:
            es = problem.es_cache[method] = evo.evosax_es(
                method, np.asarray(x, float),
                args.sigma * (2 if method in ("evosax_cma", "evosax_sep_cma") else 1),
                popsize_of(args, problem.n), args.lr)
        key, k0 = jax.random.split(key)
        state = es.init(k0)
    next_eval[0] = eval_every
    while counter["wall"] < args.budget_s and counter["env"] < budget:
        if args.max_iterations is not None and counter["it"] >= args.max_iterations:
            break
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        if grad_kind:
            if method in ANNEALED:  # tune.py's schedule over the fraction of the budget spent
                frac = counter["env"] / budget
                temps = (ge.anneal(frac, 0.1, 0.01), ge.anneal(frac, 0.02, 0.005))
                gradient_fn[0] = problem.with_settings(*temps, **truncation)
                log.setdefault("temperature", []).append(temps[0])
            if grad_kind == "recipe":
                g, info = recipe_gradient(), None
            else:
                if grad_kind == "pathwise":
                    idx = batch_rows(r)
                else:  # antithetic pairs share their examples
                    half = batch_rows(r // 2)
                    idx = jnp.concatenate([half, half])
                _, g, _, info = ge.estimate(
                    grad_kind, k, x, args.sigma, r, lambda X: forward_rows(X, idx),
                    lambda X: gradient_rows(X, idx))
            if info is not None:
                a = float(info.alpha)
                log["alpha"].append(a if math.isfinite(a) else None)
            if bool(jnp.all(jnp.isfinite(g))):
                upd, opt_state = opt.update(g, opt_state, x)
                x = optax.apply_updates(x, upd)
            else:
                log["skipped"] = log.get("skipped", 0) + 1
            jax.block_until_ready(x)
        else:
            if method == "guided_es":
                m = jnp.asarray(es.mean(state), jnp.float32)
                idx = batch_rows(r)
                _, gr = gradient_rows(jnp.broadcast_to(m, (r, problem.n)), idx)
                state = state._replace(grad=jnp.mean(gr, axis=0))
            population, state = es.ask(k, state)
            fitness = evaluate_population(population)
            state = es.tell(population, fitness, state)
            x = jnp.asarray(es.mean(state), jnp.float32)
            jax.block_until_ready(x)
        dt = time.perf_counter() - t0
        if problem.cluster.num_processes > 1:  # the slowest process's: all stop alike
            dt = float(problem.cluster.allgather(np.float64(dt)).max())
        counter["wall"] += dt
        counter["it"] += 1
        if counter["env"] >= next_eval[0] or counter["env"] >= budget:
            record(x)
            next_eval[0] = counter["env"] + eval_every
    if curve[-1]["iteration"] != counter["it"]:
        record(x)
    if method == "pycma_ipop":
        log["restarts"] = state.restarts
        log["final_popsize"] = state.popsize
    return curve, np.asarray(x, float), log


def config_of(args):
    return {"plant": args.plant, "horizon_periods": args.horizon, "batch": args.batch,
            "rows": args.rows, "popsize": args.popsize, "budget_s": args.budget_s,
            "budget_env_steps": args.budget_env_steps, "window": args.window,
            "recipe_batch": args.recipe_batch, "anneal": {"limiter": [0.1, 0.01],
                                                          "friction": [0.02, 0.005]},
            "sigma": args.sigma, "lr": args.lr, "heldout_examples": args.heldout_calls * args.rows
            * args.batch, "heldout_seed": HELDOUT_SEED, "evals": args.evals,
            "smooth_temperature": SMOOTH_T, "smooth_friction_temperature": SMOOTH_FRICTION_T,
            "quick": args.quick, "max_iterations": args.max_iterations}


def device_name():
    d = jax.devices()[0]
    return f"{d.platform}: {d.device_kind}"


def target_of(paper_loss, runs):
    """``(target, best_median)``: max(0.5 × paper, the best (method, size)'s median over seeds of
    its best held-out loss)."""
    groups = {}
    for r in runs:
        groups.setdefault((r["method"], r["n_params"]), []).append(
            min(c["heldout_exact_loss"] for c in r["curve"]))
    best_median = min(float(np.median(v)) for v in groups.values()) if groups else float("inf")
    return max(0.5 * paper_loss, best_median), best_median


def first_reach(curve, target):
    for c in curve:
        if c["heldout_exact_loss"] <= target:
            return c
    return None


def _ratio(numerator, denominator):
    """``numerator / denominator``, or None when either is missing or the denominator is 0 (a
    method that reached the target at its starting point: the ratio is undefined)."""
    if numerator is None or denominator is None or denominator == 0:
        return None
    return numerator / denominator


def summarise(paper_loss, runs, budget_s):
    target, best_median = target_of(paper_loss, runs)
    table, per_group = [], {}
    for r in runs:
        hit = first_reach(r["curve"], target)
        last = r["curve"][-1]
        table.append({"method": r["method"], "family": FAMILY[r["method"]],
                      "n_params": r["n_params"], "seed": r["seed"], "device": r["device"],
                      "reached": hit is not None,
                      "env_steps_to_target": hit["env_steps"] if hit else None,
                      "wall_s_to_target": hit["wall_s"] if hit else None,
                      "heldout_exact_loss": last["heldout_exact_loss"],
                      "heldout_survival": r["heldout_survival"]})
        per_group.setdefault((r["n_params"], r["method"]), []).append(table[-1])
    groups = []
    for (n, m), rows in sorted(per_group.items()):
        reached = [x for x in rows if x["reached"]]

        def med(key, rows_=rows):  # median over seeds, a seed that never reached counts as inf
            vals = [x[key] if x["reached"] else math.inf for x in rows_]
            v = float(np.median(vals))
            return v if math.isfinite(v) else None

        groups.append({"n_params": n, "method": m, "family": FAMILY[m], "seeds": len(rows),
                       "reached": len(reached),
                       "median_env_steps_to_target": med("env_steps_to_target"),
                       "median_wall_s_to_target": med("wall_s_to_target"),
                       "median_heldout_exact_loss": float(np.median(
                           [x["heldout_exact_loss"] for x in rows])),
                       "median_heldout_survival": float(np.median(
                           [x["heldout_survival"] for x in rows]))})
    checks = {}
    for n in sorted({g["n_params"] for g in groups}):
        gs = [g for g in groups if g["n_params"] == n]

        def best(fam, key, gs_=gs):
            c = [g for g in gs_ if g["family"] == fam and g[key] is not None]
            return min(c, key=lambda g: g[key]) if c else None

        bg, be = best("gradient", "median_env_steps_to_target"), best("es",
                                                                     "median_env_steps_to_target")
        bgw, bew = best("gradient", "median_wall_s_to_target"), best("es", "median_wall_s_to_target")
        lg = min((g for g in gs if g["family"] == "gradient"),
                 key=lambda g: g["median_heldout_exact_loss"], default=None)
        le = min((g for g in gs if g["family"] == "es"),
                 key=lambda g: g["median_heldout_exact_loss"], default=None)
        checks[str(n)] = {
            "best_gradient_by_env_steps": bg and [bg["method"], bg["median_env_steps_to_target"]],
            "best_es_by_env_steps": be and [be["method"], be["median_env_steps_to_target"]],
            "best_gradient_by_wall": bgw and [bgw["method"], bgw["median_wall_s_to_target"]],
            "best_es_by_wall": bew and [bew["method"], bew["median_wall_s_to_target"]],
            "env_steps_ratio_es_over_gradient": _ratio(be and be["median_env_steps_to_target"],
                                                       bg and bg["median_env_steps_to_target"]),
            "wall_ratio_es_over_gradient": _ratio(bew and bew["median_wall_s_to_target"],
                                                  bgw and bgw["median_wall_s_to_target"]),
            "best_gradient_loss_at_budget": lg and [lg["method"], lg["median_heldout_exact_loss"]],
            "best_es_loss_at_budget": le and [le["method"], le["median_heldout_exact_loss"]],
            "gradient_no_worse_at_budget": (lg["median_heldout_exact_loss"]
                                            <= le["median_heldout_exact_loss"]) if lg and le else None,
        }
        c = checks[str(n)]
        ratios = (c["env_steps_ratio_es_over_gradient"], c["wall_ratio_es_over_gradient"])
        c["moonshot"] = bool(n >= 50 and bg is not None and bgw is not None and (
            be is None or (None not in ratios and ratios[0] >= 10 and ratios[1] >= 3))
                             and bool(c["gradient_no_worse_at_budget"]))
    return target, best_median, table, groups, checks


def plots(out, runs, target, paper_loss):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["n_params"] for r in runs})
    methods = [m for m in METHODS if any(r["method"] == m for r in runs)]
    colors = {m: plt.get_cmap("tab20")(i % 20) for i, m in enumerate(METHODS)}
    for xkey, fname, xlabel in (("env_steps", "loss_vs_env_steps.png", "env-steps"),
                                ("wall_s", "loss_vs_wall.png", "wall time (s), compile excluded")):
        fig, axes = plt.subplots(1, len(sizes), figsize=(5.2 * len(sizes), 4), squeeze=False)
        for ax, n in zip(axes[0], sizes):
            for m in methods:
                rs = [r for r in runs if r["n_params"] == n and r["method"] == m]
                if not rs:
                    continue
                hi = max(r["curve"][-1][xkey] for r in rs)
                grid = np.linspace(0, hi, 60) if hi > 0 else np.zeros(1)
                ys = []
                for r in rs:  # each seed's held-out loss, held until its next evaluation
                    xs = np.array([c[xkey] for c in r["curve"]])
                    ls = np.array([c["heldout_exact_loss"] for c in r["curve"]])
                    pos = np.clip(np.searchsorted(xs, grid, side="right") - 1, 0, len(xs) - 1)
                    y = ls[pos]
                    y[grid > xs[-1]] = np.nan
                    ys.append(y)
                ys = np.array(ys)
                with np.errstate(all="ignore"):
                    med = np.nanmedian(ys, axis=0)
                    lo, hi_ = np.nanmin(ys, axis=0), np.nanmax(ys, axis=0)
                ls_ = "-" if FAMILY[m] == "gradient" else "--"
                ax.plot(grid, med, ls_, color=colors[m], label=m)
                ax.fill_between(grid, lo, hi_, color=colors[m], alpha=0.15)
            ax.axhline(target, color="k", lw=0.8, ls=":", label="target")
            ax.axhline(paper_loss, color="grey", lw=0.8, ls="-.", label="paper")
            ax.set(title=f"n = {n}", xlabel=xlabel, ylabel="held-out exact loss", yscale="log")
            ax.grid(alpha=0.3)
        axes[0][0].legend(fontsize=7)
        fig.suptitle("Median over seeds (band: min to max)")
        fig.tight_layout()
        fig.savefig(out / fname, dpi=100)
        plt.close(fig)


def markdown_table(result) -> str:
    """The groups of a ``tuning.json`` as a Markdown table (medians over seeds)."""
    def fmt(v, spec):
        return "not reached" if v is None else format(v, spec)

    lines = ["| n | method | family | reached | env-steps to target | wall to target (s) | "
             "held-out loss at budget | survival at budget |", "|---|---|---|---|---|---|---|---|"]
    for g in result["groups"]:
        lines.append(f"| {g['n_params']} | {g['method']} | {g['family']} | {g['reached']}/"
                     f"{g['seeds']} | {fmt(g['median_env_steps_to_target'], '.3g')} | "
                     f"{fmt(g['median_wall_s_to_target'], '.2f')} | "
                     f"{g['median_heldout_exact_loss']:.4g} | {g['median_heldout_survival']:.3f} |")
    return "\n".join(lines)


def main(argv=None):
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--table"]:  # print the tables of a finished tuning.json
        result = read_json(argv[1])
        print(f"target {result['target_loss']:.4g}, paper {result['paper_heldout_exact_loss']:.4g}, "
              f"device {result['device']}")
        print(markdown_table(result))
        print(json.dumps(result["checks"], indent=1))
        return
    args = parse(argv)
    jax.config.update("jax_enable_x64", False)
    if any(m in evo.EVOSAX_METHODS for ms in args.size_methods.values() for m in ms):
        why = evo.evosax_available()
        if why:
            raise SystemExit(f"{why}; install the [bench] extra or leave out "
                             f"{sorted(evo.EVOSAX_METHODS)}")
    robot = paper_robot()
    dist, yaw = tu.training_distribution(args.plant)
    config = config_of(args)
    digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]
    runs_dir = args.out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    device = device_name()
    print(f"device {device}; config {config}", flush=True)
    runs, compiles, paper_loss = [], {}, None
    if args.summarise_only:
        runs = [rec for n in args.sizes for s in range(args.seeds) for m in args.size_methods[n]
                if (p := runs_dir / f"n{n}_{m}_s{s}.json").exists()
                and (rec := read_json(p)).get("config_hash") == digest]
        devices = sorted({r["device"] for r in runs})
        if not runs or len(devices) != 1 or not (runs_dir / "paper.json").exists():
            raise SystemExit(f"--summarise-only: {runs_dir} holds {len(runs)} finished runs of "
                             f"this configuration on {devices or 'no device'} (need at least one, "
                             "all on one device, and paper.json)")
        device = devices[0]
        compiles = {"note": "summarised from runs made elsewhere; compile times not recorded"}
    todo = [(n, s, m) for n in args.sizes for s in range(args.seeds)
            for m in args.size_methods[n]]
    bar = tqdm(total=len(todo), desc="runs", unit="run", disable=args.summarise_only)
    for n in [] if args.summarise_only else args.sizes:
        pending = []
        for s in range(args.seeds):
            for m in args.size_methods[n]:
                path = runs_dir / f"n{n}_{m}_s{s}.json"
                if path.exists():
                    rec = read_json(path)
                    if rec.get("schema") == RUN_SCHEMA and rec.get("config_hash") == digest:
                        runs.append(rec)
                        bar.update(1)
                        continue
                pending.append((s, m, path))
        cluster = args.cluster
        if cluster.num_processes > 1:  # every process must run the same runs (one shared DIR)
            mine = json.dumps([p.name for *_, p in pending])
            cluster.publish(f"tb/pending/{n}/{cluster.process_id}", mine)
            leader = cluster.read(f"tb/pending/{n}/0")
            cluster.agree(f"tb/pending_agreed/{n}", None if mine == leader else
                          f"{runs_dir} shows process {cluster.process_id} other finished runs "
                          "than process 0: is it one shared filesystem?")
        paper_path = runs_dir / "paper.json"
        if not pending and paper_path.exists():
            paper_loss = read_json(paper_path)["heldout_exact_loss"]
            continue
        problem = Problem(n, args, robot, dist, yaw, args.cluster)
        problem.heldout_idx()
        compiles[str(n)] = problem.warm()
        t0 = time.perf_counter()
        # three untimed iterations of each method: its host-side ops compile here (evosax's
        # ask/tell compile twice: the state's pytree types settle after the first tell)
        warm = argparse.Namespace(**{**vars(args), "max_iterations": 3, "budget_s": 1e9,
                                     "budget_env_steps": 1e18,
                                     "evals": 1})
        for m in args.size_methods[n]:
            run_one(problem, m, 10_000, warm)
        compiles[str(n)]["methods_warmup_s"] = time.perf_counter() - t0
        tqdm.write(f"n = {n}: compiled {compiles[str(n)]}")
        if paper_loss is None:
            paper_loss = problem.heldout_loss(problem.x0)
            paper_survival = problem.survival(problem.x0)
            if args.cluster.leader:
                atomic_write_json(paper_path, {"schema": RUN_SCHEMA + ".paper",
                                               "config_hash": digest,
                                               "heldout_exact_loss": paper_loss,
                                               "heldout_survival": paper_survival})
            tqdm.write(f"paper controller: held-out exact loss {paper_loss:.5g}")
        for s, m, path in pending:  # seeds outermost: a load change hits every method alike
            curve, x, log = run_one(problem, m, s, args)
            rec = {"schema": RUN_SCHEMA, "version": VERSION, "config_hash": digest, "method": m,
                   "n_params": n, "seed": s, "device": device, "curve": curve,
                   "heldout_survival": problem.survival(x), "final_x": x.tolist(), "log": log}
            if args.cluster.leader:
                atomic_write_json(path, rec)
            runs.append(rec)
            bar.update(1)
            bar.set_postfix(n=n, method=m, loss=f"{curve[-1]['heldout_exact_loss']:.4g}")
    bar.close()
    if not args.cluster.leader:
        print(f"process {args.cluster.process_id}: done; process 0 writes {args.out}")
        return
    paper = read_json(runs_dir / "paper.json")
    target, best_median, table, groups, checks = summarise(paper["heldout_exact_loss"], runs,
                                                           args.budget_s)
    result = {"schema": SCHEMA, "version": VERSION, "config": config, "config_hash": digest,
              "device": device, "provenance": provenance(),
              "paper_heldout_exact_loss": paper["heldout_exact_loss"],
              "paper_heldout_survival": paper["heldout_survival"],
              "target_rule": "max(0.5 x paper held-out exact loss, min over (method, size) of the "
                             "median over seeds of each run's best held-out exact loss)",
              "best_median_loss": best_median, "target_loss": target,
              "env_step_convention": "forward rollout of H periods = H env-steps per example; "
                                     "value-and-gradient = 2H (one forward + one backward pass)",
              "compile_s": compiles, "runs": table, "groups": groups, "checks": checks,
              "curves": [{"method": r["method"], "n_params": r["n_params"], "seed": r["seed"],
                          "curve": r["curve"], "log": r["log"]} for r in runs]}
    atomic_write_json(args.out / "tuning.json", result)
    plots(args.out, runs, target, paper["heldout_exact_loss"])
    print(f"target loss {target:.5g} (paper {paper['heldout_exact_loss']:.5g}, best median "
          f"{best_median:.5g})")
    for g in groups:
        print(f"n={g['n_params']:4d} {g['method']:14s} reached {g['reached']}/{g['seeds']}  "
              f"env-steps {g['median_env_steps_to_target']}  wall {g['median_wall_s_to_target']}  "
              f"loss@budget {g['median_heldout_exact_loss']:.4g}  "
              f"survival {g['median_heldout_survival']:.3f}")
    print(json.dumps(checks, indent=1))
    print(f"wrote {args.out}/tuning.json and figures")


if __name__ == "__main__":
    main()
