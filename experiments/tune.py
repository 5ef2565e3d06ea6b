"""Gradient tuning of the proposed controller's gains, η* and α, validated on the exact law.

    python experiments/tune.py --out DIR [--method auto|cma|windowed_adaptive|windowed|pathwise]
        [--window K] [--steps K] [--batch B] [--robot robot.json]
        [--init paper] [--seed S] [--resume] [--quick] [--plant longitudinal|full]
    python experiments/tune.py --controller module:object --out DIR [--steps K] [--batch B]
        [--seed S] [--lr LR] [--resume] [--checkpoint-every K] [--quick] [--plant ...]

``--method`` picks the tuner (default ``auto``: ``cma`` on the paper path, ``windowed_adaptive``
with ``--controller``, the winners of ``benchmarks/tuning_cpu.json`` at those sizes):
``pathwise`` is the full-horizon gradient of the smooth loss; ``windowed`` cuts its backward pass
every ``--window`` periods and adds the LQR terminal value there (``tuning.Truncation``);
``windowed_adaptive`` also cuts at every stick/slip switch; ``cma`` is pycma CMA-ES with IPOP
restarts on the exact loss at the same env-step budget (:func:`cma_train`). The gradient methods
train on the smooth relaxation (limiter temperature annealed 0.1 -> 0.01, smooth friction) over
batches of Monte-Carlo surfaces with optax Adam and global-norm clipping, checkpointing atomically
every few steps with a SHA-256 (``--resume`` continues bit for bit, however often the run was
killed; a damaged checkpoint is refused). A NaN loss or gradient skips the update and
is logged. Then it freezes the tuned law into ``DIR/frozen_controller.json``, checks the pathwise
gradient against finite differences of the exact law, measures the relaxation gap, evaluates the
exact tuned controller against the paper's on held-out surfaces (a different seed) and on MJX,
runs a CMA-ES baseline with the same simulation budget, and draws the figures.

``--plant full`` trains on the full 3D plant and tunes the yaw gains with the rest
(``tuning.FULL_FIELDS``): half the training examples have their ice under one wheel and every
reference gets a yaw-rate step U(−1, 1) rad/s at its t_step; the held-out surfaces all have the
ice under one wheel, and the tuned law is also evaluated with the paper's yaw gains.

``--controller module:object`` (``experiments/_controllers.py``) tunes any
:class:`twipjax.control.interface.Controller` instead (:func:`tune_controller`): the same recipe
(Adam with global-norm clipping, the temperature anneal 0.1 -> 0.01 and the smooth-friction
schedule, batch, horizon curriculum, the same checkpoints and ``--resume``) moving the law's
unconstrained coordinates ``u = controller.unconstrain(controller.params)``, flattened with
``jax.flatten_util.ravel_pytree`` for the optimiser state and the checkpoint; the loss is
:func:`twipjax.optimize.tuning.batch_loss` with the law as ``base``. Then the exact loss
(temperature 0, exact friction) and the survival of the law at its initial parameters, the
tuned law, the CMA-ES baseline's best (same budget, on the flattened ``u``) and the paper's
proposed law on held-out surfaces (seed + 1000); ``DIR/summary.json`` (``schema``
``twipjax.tune_controller``: the tuned parameters as nested lists, provenance),
``DIR/loss_history.png``, and ``DIR/frozen_controller.json`` when
``twipjax.control.frozen.config_from_controller`` exists and accepts the law (else summary.json's
``frozen`` is null and ``frozen_reason`` says why). ``--robot`` is the plants' nominal robot and
the paper law's model; the user law keeps its own parameters (its model among them, if it has
one). ``--init``, ``--estimator-gradients`` and ``--check`` belong to the paper path; the
gradient check, the landscape, the MJX check and the scenario figure are the paper path's only.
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
import _controllers as user_laws  # noqa: E402
from _common import f32, git_commit, load_robot, provenance  # noqa: E402
from _results import COMMITTED, add_check_argument, check  # noqa: E402

from twipjax.control.controller import paper_controller  # noqa: E402
from twipjax.control.frozen import FrozenController, config_from_params  # noqa: E402
from twipjax.jsonio import atomic_write_json, read_json, verify_checksum, with_checksum  # noqa: E402
from twipjax.optimize import gradient_estimators as ge  # noqa: E402
from twipjax.optimize import monte_carlo as mc  # noqa: E402
from twipjax.optimize import tuning as tu  # noqa: E402
from twipjax.scenarios import stack  # noqa: E402

CHECKPOINT_SCHEMA = "twipjax.tune_checkpoint"
METHODS = ("pathwise", "windowed", "windowed_adaptive", "cma")
"""``--method``: the full-horizon pathwise gradient, or windowed backpropagation with the LQR
terminal value (``tuning.Truncation``), with cuts at stick/slip switches too (adaptive); or
pycma CMA-ES with IPOP restarts on the exact loss (``cma``, :func:`cma_train`)."""
DEFAULT_METHOD = "auto"
"""``auto`` resolves, from the tuning benchmark (``benchmarks/tuning_cpu.json``), to the family
that reached the target first at the run's size: ``cma`` on the paper path (6 parameters, 8 with
the yaw gains; CMA-ES reached the target on 5/5 seeds in fewer env-steps than any gradient
method there), ``windowed_adaptive`` with ``--controller`` (the only method that reached the
target on the 321-parameter residual law, and the most reliable one at 51 and 501)."""
DT = 1e-3


def parse(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=None, help="optimiser steps (default 150; quick 6)")
    ap.add_argument("--batch", type=int, default=None, help="examples per step (default 32; quick 2)")
    ap.add_argument("--robot", default=None)
    ap.add_argument("--init", default="paper", choices=("paper",))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--method", default=DEFAULT_METHOD, choices=("auto",) + METHODS,
                    help="the tuner (module docstring; default %(default)s: cma on the paper "
                         "path, windowed_adaptive with --controller)")
    ap.add_argument("--window", type=int, default=200, metavar="K",
                    help="--method windowed*: periods per backpropagation window")
    ap.add_argument("--estimator-gradients", default="off", choices=("on", "off"),
                    help="reverse mode through the difference estimators ω̇, θ̈, V̇ (on), or treat "
                         "them as measured constants (off, default: the full pathwise gradient "
                         "explodes on noisy sensors)")
    ap.add_argument("--resume", action="store_true",
                    help="continue from DIR/checkpoint.json (bit for bit; a damaged checkpoint, "
                         "detected by its SHA-256, is refused)")
    ap.add_argument("--checkpoint-every", type=int, default=5, metavar="K",
                    help="write the checkpoint every K optimiser steps (default 5)")
    ap.add_argument("--plant", default="longitudinal", choices=("longitudinal", "full"),
                    help="training and held-out plant; full also tunes the yaw gains, trains with "
                         "one-wheel ice (half the examples) and yaw-rate references "
                         "U(-1, 1) rad/s, and holds out one-wheel surfaces only")
    ap.add_argument("--quick", action="store_true", help="a tiny run for tests")
    ap.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)
    add_check_argument(ap, COMMITTED / "tune" / "summary.json")
    user_laws.add_argument(ap, "tune it instead of the paper's law (the generic path, module "
                               "docstring)")
    args = ap.parse_args(argv)
    if len(args.controller) > 1:
        raise SystemExit(f"--controller: tune.py tunes one controller at a time, got "
                         f"{len(args.controller)}")
    user_laws.check_syntax(args.controller)
    if args.controller and args.check is not None:
        raise SystemExit("--check compares the paper path's committed result; it does not apply "
                         "with --controller")
    if args.check == COMMITTED / "tune" / "summary.json" and args.plant == "full":
        args.check = COMMITTED / "tune_full" / "summary.json"  # --plant full's committed run
    if args.method == "auto":
        args.method = "windowed_adaptive" if args.controller else "cma"
    args.steps = args.steps or (6 if args.quick else 150)
    args.batch = args.batch or (2 if args.quick else 32)
    if args.steps <= 0 or args.batch <= 0 or args.checkpoint_every <= 0 or args.window <= 0:
        ap.error("--steps, --batch, --checkpoint-every and --window must be positive")
    return args



def cma_train(args, x0, loss, env_per_step, ckpt_path, digest):
    """``--method cma``: pycma CMA-ES with its default population and IPOP restarts
    (``evolution.pycma_ipop``, σ₀ 0.2, seed ``--seed``) from ``x0`` on the exact loss, each
    generation on the next training batch (quick: the fixed one), until the run's env-step budget
    (``--steps`` × one gradient step's, the same-budget rule of the CMA-ES baseline) is spent.
    Returns ``(the search mean as float32, history)``, or ``(None, history)`` when stopped by
    ``--stop-after`` (generations). The checkpoint holds every generation's fitness; a resume
    replays them through ask/tell (pycma is deterministic from its seed), so the search state is
    restored exactly without storing pycma's objects."""
    from twipjax.optimize import evolution as evo

    es = evo.pycma_ipop(np.asarray(x0, float), 0.2, args.seed)
    state = es.init(None)
    history, start = [], 0
    if args.resume and ckpt_path.exists():
        _, _, start, history = read_checkpoint(ckpt_path, digest, ())
        for h in history:  # replay: the same populations, told the same fitness
            pop, state = es.ask(None, state)
            state = es.tell(pop, np.asarray(h["fitness"]), state)
        if stopped_at_resume(args, start):
            return None, history

    def save_checkpoint(step):
        write_checkpoint(ckpt_path, digest, step, np.asarray(es.mean(state)).tolist(), (),
                         history)

    budget = args.steps * env_per_step
    used = sum(h["popsize"] for h in history) * env_per_step
    gen = start
    bar = tqdm(total=budget, initial=used, desc="tune cma", unit="env-step")
    while used < budget:
        pop, state = es.ask(None, state)
        idx = jnp.arange(args.batch) if args.quick else jnp.arange(gen * args.batch,
                                                                   (gen + 1) * args.batch)
        f = [float(loss(jnp.asarray(x, jnp.float32), idx)) for x in pop]
        f = [v if math.isfinite(v) else 1e6 for v in f]
        state = es.tell(pop, np.asarray(f), state)
        used += len(pop) * env_per_step
        history.append({"step": gen, "loss": float(min(f)), "mean_loss": float(np.mean(f)),
                        "skipped": False, "popsize": len(pop), "restarts": state.restarts,
                        "env_steps": used, "fitness": f})
        bar.update(len(pop) * env_per_step)
        bar.set_postfix(best=f"{min(f):.4g}", popsize=len(pop))
        if finish_step(args, gen, True, 0, save_checkpoint):
            return None, history
        gen += 1
    bar.close()
    save_checkpoint(gen)
    return jnp.asarray(es.mean(state), jnp.float32), history


def truncation_of(args, robot):
    """The training gradient's :class:`~twipjax.optimize.tuning.Truncation` for ``--method``
    (None for ``pathwise``, the full-horizon gradient, the program of earlier runs, and for
    ``cma``, which takes no gradient)."""
    if args.method in ("pathwise", "cma"):
        return None
    return tu.Truncation(window=args.window, contact_switch=args.method == "windowed_adaptive",
                         value=jnp.asarray(tu.value_matrix(robot), jnp.float32))


def method_config(args) -> dict:
    """The config entries of ``--method`` (none for the default pathwise: earlier runs' hashes
    stay valid)."""
    if args.method in ("pathwise", "cma"):
        return {} if args.method == "pathwise" else {"method": "cma"}
    return {"method": args.method, "window": args.window}


def schedules(k, total, horizon_steps, quick):
    frac = k / max(total - 1, 1)
    temperature = ge.anneal(frac, 0.1, 0.01)
    friction_t = ge.anneal(frac, 0.02, 0.005)
    ramp = min(1.0, frac / 0.6)
    h0 = horizon_steps if quick else 2000
    horizon = int(h0 + ramp * (horizon_steps - h0))
    return temperature, friction_t, horizon


def read_checkpoint(path, digest, opt_state):
    """``(params, opt_state, step, history)`` of the checkpoint at ``path``, its optimiser state
    in the shapes and dtypes of ``opt_state``; a damaged file (SHA-256) or a checkpoint of another
    configuration stops the run with a message, never resumes from it."""
    try:
        ck = verify_checksum(read_json(path), str(path))
    except ValueError as e:  # truncated, edited or damaged: refuse, never resume from it
        raise SystemExit(f"{e}. Delete it to start the run over (or restore a copy).") from None
    if ck.get("schema") != CHECKPOINT_SCHEMA or ck.get("config_hash") != digest:
        raise SystemExit(f"{path}: not a checkpoint of this configuration")
    leaves, treedef = jax.tree.flatten(opt_state)
    opt_state = jax.tree.unflatten(treedef, [jnp.asarray(v, dtype=leaf.dtype).reshape(leaf.shape)
                                             for v, leaf in zip(ck["opt_state"], leaves)])
    print(f"resumed at step {ck['step']}")
    return ck["params"], opt_state, ck["step"], ck["history"]


def write_checkpoint(path, digest, step, params: list, opt_state, history):
    """Write the checkpoint atomically, with its SHA-256 (``params``: the flat coordinates)."""
    atomic_write_json(path, with_checksum({
        "schema": CHECKPOINT_SCHEMA, "version": 1, "config_hash": digest, "step": step,
        "params": params,
        "opt_state": [np.asarray(x).ravel().tolist() for x in jax.tree.leaves(opt_state)],
        "history": history}))


def stopped_at_resume(args, start) -> bool:
    """Whether a resumed run is already at ``--stop-after`` (then it says so and stops)."""
    if args.stop_after is not None and start >= args.stop_after:
        print(f"stopped after step {start}; run again with --resume")
        return True
    return False


def finish_step(args, k, finite, dropped, save_checkpoint) -> bool:
    """After optimiser step ``k``: report a skipped update or dropped examples, checkpoint every
    ``--checkpoint-every`` steps and at the end, and stop at ``--stop-after`` (returns True)."""
    if not finite:
        tqdm.write(f"step {k}: non-finite loss or gradient; update skipped")
    elif dropped:
        tqdm.write(f"step {k}: {dropped} of {args.batch} examples had a non-finite gradient "
                   "and were left out of the mean")
    if (k + 1) % args.checkpoint_every == 0 or k + 1 == args.steps:
        save_checkpoint(k + 1)
    if args.stop_after is not None and k + 1 >= args.stop_after:
        save_checkpoint(k + 1)
        print(f"stopped after step {k + 1}; run again with --resume")
        return True
    return False


def cma_baseline(args, x0, env_per_step, loss):
    """The CMA-ES baseline with the gradient run's simulation budget (``--steps`` × the env-steps
    of one step): pycma from ``x0`` (σ 0.2, population 6, or 4 quick), each generation on the
    next training batch (quick: the fixed one), a non-finite loss counted as 1e6.
    ``loss(x float32, idx)`` is the exact loss. Returns ``(best x as float32, history)``."""
    import cma

    budget = args.steps * env_per_step
    es = cma.CMAEvolutionStrategy(x0, 0.2, {"popsize": 6 if not args.quick else 4,
                                            "seed": args.seed + 1, "verbose": -9})
    history, used, gen = [], 0, 0
    while used < budget:
        xs = es.ask()
        idx = jnp.arange(gen * args.batch, (gen + 1) * args.batch) if not args.quick else \
            jnp.arange(args.batch)
        fs = [float(loss(jnp.asarray(x, jnp.float32), idx)) for x in xs]
        fs = [f if math.isfinite(f) else 1e6 for f in fs]
        es.tell(xs, fs)
        used += len(xs) * env_per_step
        gen += 1
        history.append({"env_steps": used, "best_loss": float(min(fs)),
                        "mean_loss": float(np.mean(fs))})
    return jnp.asarray(es.result.xbest, jnp.float32), history


def main(argv=None):
    args = parse(argv)
    jax.config.update("jax_enable_x64", False)
    if args.controller:
        return tune_controller(args)
    robot = load_robot(args.robot)
    quick = args.quick
    steps_sim = 1500 if quick else 6000  # compiled horizon, periods
    full_plant = args.plant == "full"
    fields = tu.FULL_FIELDS if full_plant else tu.PAPER_FIELDS
    dist, yaw_range = tu.training_distribution(args.plant)
    keep = 1.0 if args.estimator_gradients == "on" else 0.0
    base = f32(paper_controller("proposed", model=robot, estimator_gradients=keep))
    u0 = f32(tu.from_controller(paper_controller("proposed", model=robot)))
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))
    config = {"steps": args.steps, "batch": args.batch, "seed": args.seed, "lr": args.lr,
              "estimator_gradients": args.estimator_gradients,
              "quick": quick, "horizon_periods": steps_sim, "robot": robot._asdict(),
              "weights": tu.LossWeights()._asdict(), "init": args.init,
              "distributions": dist._asdict()}
    if full_plant:
        config.update(plant=args.plant, fields=list(fields), yaw_rate_ref=list(yaw_range))
    config.update(method_config(args))
    digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt_path = args.out / "checkpoint.json"

    # One compiled gradient program serves training, the relaxation gap and the bias check; the
    # exact loss is a second. Quick mode evaluates every fixed batch at the training batch size
    # (check, monitor, landscape), so a quick run compiles each of them once.
    masked_value_and_grad = jax.jit(
        lambda u, idx, horizon, temperature, friction_t, seed: tu.batch_value_and_grad(
            u, idx, base, seed, dist, robot, steps_sim, horizon, temperature, friction_t,
            fields=fields, plant=args.plant, yaw_rate_ref=yaw_range))
    exact_loss = jax.jit(lambda u, idx, seed: tu.batch_loss(u, idx, base, seed, dist, robot,
                                                            steps_sim, steps_sim, 0.0, 0.0,
                                                            fields=fields, plant=args.plant,
                                                            yaw_rate_ref=yaw_range))
    truncation = truncation_of(args, robot)
    if truncation is None:  # the checks' program trains too
        train_value_and_grad = masked_value_and_grad
    else:  # the training estimator's own program; the checks keep the full pathwise gradient
        train_value_and_grad = jax.jit(
            lambda u, idx, horizon, temperature, friction_t, seed: tu.batch_value_and_grad(
                u, idx, base, seed, dist, robot, steps_sim, horizon, temperature, friction_t,
                fields=fields, plant=args.plant, yaw_rate_ref=yaw_range, truncation=truncation))

    n_fixed = args.batch if quick else 16  # examples in each fixed evaluation batch
    u, opt_state, start, history = u0, optimizer.init(u0), 0, []
    if args.resume and ckpt_path.exists() and args.method != "cma":  # cma_train resumes its own
        flat, opt_state, start, history = read_checkpoint(ckpt_path, digest, opt_state)
        u = tu.unflatten(jnp.asarray(flat, jnp.float32))
        if stopped_at_resume(args, start):
            return

    def save_checkpoint(step):
        write_checkpoint(ckpt_path, digest, step, tu.flatten(u).tolist(), opt_state, history)

    env_per_step = args.batch * steps_sim
    if args.method == "cma":
        t_train = time.time()
        x, history = cma_train(
            args, tu.flatten(u0, fields),
            lambda v, idx: exact_loss(tu.unflatten(v, fields, u0), idx, args.seed),
            env_per_step, ckpt_path, digest)
        if x is None:
            return
        u = tu.unflatten(x, fields, u0)
    else:
        t_train = time.time()
        bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc="tune",
                   unit="step")
        for k in bar:
            temperature, friction_t, horizon = schedules(k, args.steps, steps_sim, quick)
            offset = 0 if quick else k * args.batch  # quick: one fixed batch (a deterministic
            # descent)
            idx = jnp.arange(offset, offset + args.batch)
            loss, grads, dropped = train_value_and_grad(u, idx, horizon, temperature, friction_t,
                                                        args.seed)
            dropped = int(dropped)
            u, opt_state, skipped = tu.safe_update(optimizer, loss, grads, opt_state, u)
            finite = not skipped
            ctrl = tu.to_controller(u, base, fields)
            history.append({"step": k, "loss": float(loss) if finite else None,
                            "skipped": not finite, "dropped_examples": dropped,
                            "temperature": temperature, "horizon_s": horizon * DT,
                            "env_steps": (k + 1) * env_per_step,
                            "eta_threshold": float(ctrl.eta_threshold),
                            "alpha": float(ctrl.alpha), "gains": np.asarray(ctrl.gains).tolist(),
                            **({"yaw_gains": np.asarray(ctrl.yaw_gains).tolist()}
                               if full_plant else {})})
            bar.set_postfix(loss=f"{float(loss):.4g}", eta=f"{float(ctrl.eta_threshold):.3f}",
                            alpha=f"{float(ctrl.alpha):.3f}")
            if finish_step(args, k, finite, dropped, save_checkpoint):
                return
        bar.close()
    train_time = time.time() - t_train
    tuned = tu.to_controller(u, base, fields)._replace(temperature=0.0)
    paper = base

    # Freeze ---------------------------------------------------------------------------------
    final_loss = next((h["loss"] for h in reversed(history) if h["loss"] is not None), None)
    # Fields the run never tunes are frozen from the float64 reference controller, so the file
    # holds 0.001 s and 2π exactly rather than their float32 roundings.
    exact = paper_controller("proposed", model=robot)
    frozen = FrozenController(config_from_params(
        jax.tree.map(np.asarray, tuned)._replace(
            mode=2, model=robot, dt=exact.dt, encoder_period=exact.encoder_period,
            mtt_slew_rate=exact.mtt_slew_rate, filter_time_constant=exact.filter_time_constant,
            yaw_gains=np.asarray(tuned.yaw_gains, float) if full_plant else exact.yaw_gains),
        {"source": f"experiments/tune.py ({args.steps} steps, batch {args.batch})",
         "loss": final_loss, "seed": args.seed, "git_commit": git_commit()}))
    frozen.save(args.out / "frozen_controller.json")
    FrozenController.load(args.out / "frozen_controller.json")

    # Relaxation gap and gradient bias check (fixed batch) -------------------------------------
    check_idx = jnp.arange(10_000, 10_000 + n_fixed)
    t_end, f_end, _ = schedules(args.steps - 1, args.steps, steps_sim, quick)
    smooth_at = float(masked_value_and_grad(u, check_idx, steps_sim, t_end, f_end, args.seed)[0])
    exact_at = float(exact_loss(u, check_idx, args.seed))
    bias = []
    points = [("paper init", u0), ("tuned", u)]
    h = 0.02
    key = jax.random.PRNGKey(args.seed + 7)
    for name, point in points:
        _, g, dropped = masked_value_and_grad(point, check_idx, steps_sim, t_end, f_end, args.seed)
        gv = tu.flatten(g, tu.PAPER_FIELDS)
        dirs = [gv / (np.linalg.norm(gv) + 1e-30)]
        key, sub = jax.random.split(key)
        r = np.asarray(jax.random.normal(sub, gv.shape))
        dirs.append(r / np.linalg.norm(r))
        for j, d in enumerate(dirs):
            pv = tu.flatten(point, tu.PAPER_FIELDS)
            up = tu.unflatten(jnp.asarray(pv + h * d, jnp.float32), tu.PAPER_FIELDS, point)
            dn = tu.unflatten(jnp.asarray(pv - h * d, jnp.float32), tu.PAPER_FIELDS, point)
            fd = (float(exact_loss(up, check_idx, args.seed))
                  - float(exact_loss(dn, check_idx, args.seed))) / (2 * h)
            bias.append({"point": name, "direction": "gradient" if j == 0 else "random",
                         "pathwise": float(gv @ d), "zeroth_order_exact": fd,
                         "dropped_examples": int(dropped)})

    # Held-out Monte-Carlo with the exact controllers --------------------------------------------
    n_eval = 64 if quick else 1000
    names, held, held_dist = ["paper", "tuned"], [paper, tuned], dist
    if full_plant:  # one-wheel surfaces only; and the tuned law with the paper's yaw gains
        held_dist = dist._replace(one_wheel_prob=1.0)
        names.append("tuned_paper_yaw_gains")
        held.append(tuned._replace(yaw_gains=paper.yaw_gains))
    ctrls = f32(stack([jax.tree.map(np.asarray, c) for c in held]))
    run = jax.jit(lambda idx: mc.run_chunk(idx, args.seed + 1000, held_dist, robot, ctrls,
                                           args.plant, duration=steps_sim * DT))
    outcomes = {}
    for a in range(0, n_eval, 512):
        _, o = run(jnp.arange(a, min(a + 512, n_eval)))
        for k2 in o._fields:
            outcomes.setdefault(k2, []).append(np.asarray(getattr(o, k2)))
    outcomes = {k2: np.concatenate(v) for k2, v in outcomes.items()}
    held_out = mc.summarize(outcomes, names)

    # MJX check of the four paper scenarios -------------------------------------------------------
    mjx_result = None
    if not quick:
        from twipjax.optimize import reproduce
        from twipjax.scenarios import SCENARIOS, paper_scenario

        jax.config.update("jax_enable_x64", True)
        r64 = robot
        cases, data, cs = [], [], []
        p_np = jax.tree.map(lambda x: np.asarray(x, dtype=np.float64)
                            if np.asarray(x).dtype.kind == "f" else np.asarray(x), paper)
        t_np = jax.tree.map(lambda x: np.asarray(x, dtype=np.float64)
                            if np.asarray(x).dtype.kind == "f" else np.asarray(x), tuned)
        for name in SCENARIOS:
            d, _ = paper_scenario(name, r64, plant="mjx")
            for label, c in (("paper", p_np), ("tuned", t_np)):
                cases.append((name, label))
                data.append(d)
                cs.append(c._replace(model=r64))
        o = jax.jit(lambda d, c: reproduce.grid_outcomes(r64, d, c, plant="mjx"))(stack(data),
                                                                                   stack(cs))
        mjx_result = [{"scenario": s, "controller": c, "fell": bool(o.fell[i]),
                       "max_abs_pitch_deg": float(o.max_abs_pitch_deg[i])}
                      for i, (s, c) in enumerate(cases)]
        jax.config.update("jax_enable_x64", False)

    # CMA-ES baseline with the same simulation budget ----------------------------------------------
    if args.method == "cma":  # the tuned point is CMA-ES's: no second run of it
        xbest = jnp.asarray(tu.flatten(u, tu.PAPER_FIELDS), jnp.float32)
        cma_history = [{"env_steps": h["env_steps"], "best_loss": h["loss"],
                        "mean_loss": h["mean_loss"]} for h in history]
    else:
        xbest, cma_history = cma_baseline(
            args, tu.flatten(u0, tu.PAPER_FIELDS), env_per_step,
            lambda x, idx: exact_loss(tu.unflatten(x, tu.PAPER_FIELDS, u0), idx, args.seed))
    cma_best = tu.unflatten(xbest, tu.PAPER_FIELDS, u0)
    monitor = jnp.arange(20_000, 20_000 + n_fixed)
    monitor_losses = {
        "paper_init": float(exact_loss(u0, monitor, args.seed)),
        "gradient_tuned": float(exact_loss(u, monitor, args.seed)),
        "cma_es_best": float(exact_loss(cma_best, monitor, args.seed)),
    }
    first_batch = jnp.arange(0, args.batch)  # the examples of step 0 (in quick mode: every step)
    first_batch_losses = {"paper_init": float(exact_loss(u0, first_batch, args.seed)),
                          "gradient_tuned": float(exact_loss(u, first_batch, args.seed))}

    summary = {
        "schema": "twipjax.tune", "version": 1, "config": config, "config_hash": digest,
        "training_wall_time_s": train_time, "history": history, "cma_es_history": cma_history,
        "skipped_steps": sum(bool(h["skipped"]) for h in history),
        "dropped_examples": sum(h.get("dropped_examples", 0) for h in history),
        "tuned": {"gains": np.asarray(tuned.gains).tolist(),
                  "eta_threshold": float(tuned.eta_threshold), "alpha": float(tuned.alpha),
                  "yaw_gains": np.asarray(tuned.yaw_gains).tolist()},
        "paper": {"gains": np.asarray(paper.gains).tolist(),
                  "eta_threshold": float(paper.eta_threshold), "alpha": float(paper.alpha),
                  "yaw_gains": np.asarray(paper.yaw_gains).tolist()},
        "held_out_distribution": {"plant": args.plant, "one_wheel_prob": held_dist.one_wheel_prob,
                                  "seed": args.seed + 1000, "samples": n_eval},
        "relaxation_gap": {"smooth_loss": smooth_at, "exact_loss": exact_at},
        "gradient_bias_check": bias, "held_out": held_out, "mjx": mjx_result,
        "monitor_exact_loss": monitor_losses, "first_batch_exact_loss": first_batch_losses,
        "provenance": provenance(),
    }
    atomic_write_json(args.out / "summary.json", summary)
    plots(args.out, summary, exact_loss, u, quick, args.seed, n_fixed if quick else 8)
    plot_scenarios(args.out, robot, f32(jax.tree.map(np.asarray, paper)),
                   f32(jax.tree.map(np.asarray, tuned)), 4.0 if quick else 8.0)
    hp, ht = held_out["paper"], held_out["tuned"]
    print(f"held-out survival: paper {hp['survival_rate']:.3f} {hp['survival_wilson95']}, "
          f"tuned {ht['survival_rate']:.3f} {ht['survival_wilson95']}")
    print(f"held-out task done: paper {hp['task_rate']:.3f} {hp['task_wilson95']}, "
          f"tuned {ht['task_rate']:.3f} {ht['task_wilson95']}")
    if full_plant:
        hy = held_out["tuned_paper_yaw_gains"]
        print(f"  tuned yaw gains {summary['tuned']['yaw_gains']} vs the paper's "
              f"{summary['paper']['yaw_gains']}; the tuned law with the paper's yaw gains: "
              f"{hy['survival_rate']:.3f} {hy['survival_wilson95']}")
    print(f"exact loss on a monitor batch: {monitor_losses}")
    print(f"wrote {args.out}/frozen_controller.json, summary.json and figures")
    if args.check is not None:
        check(args.out / "summary.json", args.check)


GENERIC_SCHEMA = "twipjax.tune_controller"
HELD_OUT_NAMES = ("initial", "tuned", "cma_es_best", "paper_proposed")
"""The generic path's held-out entries: the law at its initial and tuned parameters, at CMA-ES's
best parameters, and the paper's proposed law."""


def unravel_numpy(v, template):
    """The inverse of ``ravel_pytree(template)`` as numpy float64 leaves (``ravel_pytree``'s leaf
    order, each leaf row-major), so that the untuned digits of a law stay float64 without x64."""
    leaves, treedef = jax.tree.flatten(template)
    v = np.asarray(v, dtype=float)
    out, i = [], 0
    for leaf in leaves:
        n = int(np.size(leaf))
        out.append(v[i:i + n].reshape(np.shape(leaf)))
        i += n
    if i != v.size:
        raise ValueError(f"unravel_numpy: {v.size} values for {i} coordinates")
    return jax.tree.unflatten(treedef, out)


def freeze_controller(path, controller, provenance_doc):
    """Write ``controller`` frozen by ``twipjax.control.frozen.config_from_controller`` (when the
    helper exists and accepts it) atomically to ``path``; returns ``(path or None, reason or
    None)``. A document that does not load back is removed and reported."""
    import inspect

    from twipjax.control import frozen as frozen_module

    Path(path).unlink(missing_ok=True)  # never leave an earlier run's file beside this summary
    make = getattr(frozen_module, "config_from_controller", None)
    if make is None:
        return None, "twipjax.control.frozen has no config_from_controller in this checkout"
    try:
        try:
            takes_provenance = "provenance" in inspect.signature(make).parameters
        except (TypeError, ValueError):
            takes_provenance = False
        config = (make(controller, provenance=provenance_doc) if takes_provenance
                  else make(controller))
        if isinstance(config, FrozenController):
            config = config.config
        doc = config.to_dict() if hasattr(config, "to_dict") else config
    except (ValueError, TypeError, NotImplementedError, KeyError, AttributeError) as e:
        return None, (f"config_from_controller refused {controller.name!r}: "
                      f"{type(e).__name__}: {e}")
    if not isinstance(doc, dict):
        return None, f"config_from_controller returned a {type(config).__name__}, not a document"
    atomic_write_json(path, doc)
    try:
        FrozenController.load(path)
    except (ValueError, TypeError, KeyError) as e:
        Path(path).unlink()
        return None, f"the frozen document does not load back ({type(e).__name__}: {e})"
    return str(path), None


def tune_controller(args):
    """The generic path (module docstring): tune any Controller's unconstrained coordinates."""
    from jax.flatten_util import ravel_pytree

    from twipjax.control.controller import paper_law
    from twipjax.control.interface import stack_params

    if args.method == "cma":
        raise SystemExit("--method cma belongs to the paper path; with --controller, tune.py "
                         "runs a same-budget CMA-ES on the law's coordinates as its baseline "
                         "(summary.json's cma_es_best)")
    ((spec, loaded),) = user_laws.load(args.controller)
    robot = load_robot(args.robot)
    quick = args.quick
    duration = (1500 if quick else 6000) * DT  # s, the paper path's compiled horizon
    law = f32(loaded)
    law_dt = float(law.dt)
    steps_law = int(round(duration / law_dt))  # the same horizon in the law's own periods
    full_plant = args.plant == "full"
    dist, yaw_range = tu.training_distribution(args.plant)
    try:
        u_tree = f32(law.unconstrain(law.params))
    except Exception as e:  # noqa: BLE001 - the user's function: one line, before any jit
        raise SystemExit(f"--controller {spec}: unconstrain(params) failed ({type(e).__name__}: "
                         f"{e})") from None
    leaves = jax.tree.leaves(u_tree)
    if not leaves:
        raise SystemExit(f"--controller {spec}: the law has no parameters to tune (params is "
                         "empty: a fixed law runs in monte_carlo.py and sensor_tolerance.py)")
    if any(np.asarray(x).dtype.kind != "f" for x in leaves):
        raise SystemExit(f"--controller {spec}: unconstrain(params) must give floating-point "
                         "arrays to tune (at least one)")
    u0, unravel = ravel_pytree(u_tree)
    u0 = jnp.asarray(u0, jnp.float32)
    if u0.size == 0:
        raise SystemExit(f"--controller {spec}: unconstrain(params) has no coordinates to tune")
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(args.lr))
    config = {"controller": spec, "controller_name": law.name, "controller_dt": law_dt,
              "controller_params": user_laws.params_json(loaded.params),
              "tuned_coordinates": int(u0.size), "steps": args.steps, "batch": args.batch,
              "seed": args.seed, "lr": args.lr, "quick": quick, "horizon_s": duration,
              "horizon_periods": steps_law, "robot": robot._asdict(),
              "weights": tu.LossWeights()._asdict(), "distributions": dist._asdict(),
              "plant": args.plant, "yaw_rate_ref": list(yaw_range), **method_config(args)}
    digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt_path = args.out / "checkpoint.json"

    truncation = truncation_of(args, robot)
    if truncation is not None and abs(law_dt - DT) > 1e-12:
        raise SystemExit(f"--method {args.method}: the LQR value is per {DT * 1e3:g} ms period; "
                         f"{spec} runs at {law_dt * 1e3:g} ms")

    def flat_value_and_grad(v, idx, horizon, temperature, friction_t, seed):
        loss, grads, dropped = tu.batch_value_and_grad(
            unravel(v), idx, law, seed, dist, robot, steps_law, horizon, temperature, friction_t,
            plant=args.plant, yaw_rate_ref=yaw_range, truncation=truncation)
        return loss, ravel_pytree(grads)[0], dropped

    def make_exact(d, controller, steps, to_u):
        """The exact loss (temperature 0, exact friction) of ``controller`` at ``to_u(v)``."""
        return jax.jit(lambda v, idx, seed: tu.batch_loss(
            to_u(v), idx, controller, seed, d, robot, steps, steps, 0.0, 0.0,
            plant=args.plant, yaw_rate_ref=yaw_range))

    value_and_grad = jax.jit(flat_value_and_grad)
    exact_loss = make_exact(dist, law, steps_law, unravel)

    u, opt_state, start, history = u0, optimizer.init(u0), 0, []
    if args.resume and ckpt_path.exists():
        flat, opt_state, start, history = read_checkpoint(ckpt_path, digest, opt_state)
        u = jnp.asarray(flat, jnp.float32)
        if stopped_at_resume(args, start):
            return

    def save_checkpoint(step):
        write_checkpoint(ckpt_path, digest, step, np.asarray(u).tolist(), opt_state, history)

    env_per_step = args.batch * steps_law
    t_train = time.time()
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, desc=f"tune {law.name}",
               unit="step")
    for k in bar:
        # the paper path's schedules in 1 ms periods, the horizon then in the law's own periods
        temperature, friction_t, horizon_ms = schedules(k, args.steps, round(duration / DT), quick)
        horizon = int(round(horizon_ms * DT / law_dt))
        offset = 0 if quick else k * args.batch  # quick: one fixed batch (a deterministic descent)
        idx = jnp.arange(offset, offset + args.batch)
        loss, grads, dropped = value_and_grad(u, idx, horizon, temperature, friction_t, args.seed)
        dropped = int(dropped)
        u, opt_state, skipped = tu.safe_update(optimizer, loss, grads, opt_state, u)
        finite = not skipped
        history.append({"step": k, "loss": float(loss) if finite else None, "skipped": not finite,
                        "dropped_examples": dropped, "temperature": temperature,
                        "horizon_s": horizon * law_dt, "env_steps": (k + 1) * env_per_step,
                        "distance_from_initial": float(jnp.linalg.norm(u - u0))})
        bar.set_postfix(loss=f"{float(loss):.4g}")
        if finish_step(args, k, finite, dropped, save_checkpoint):
            return
    bar.close()
    train_time = time.time() - t_train

    # CMA-ES baseline with the same simulation budget, on the flattened u ------------------------
    cma_best, cma_history = cma_baseline(args, np.asarray(u0, float), env_per_step,
                                         lambda x, idx: exact_loss(x, idx, args.seed))

    def law_at(v):
        """The loaded law (float64 where it was) with the coordinates ``v``."""
        params = loaded.constrain(unravel_numpy(np.asarray(v), u_tree), loaded.params)
        return loaded.replace(params=jax.tree.map(np.asarray, params))

    tuned, best = law_at(u), law_at(cma_best)

    # Held-out surfaces (seed + 1000): the exact loss and the survival --------------------------------
    held_seed = args.seed + 1000
    held_dist = dist._replace(one_wheel_prob=1.0) if full_plant else dist
    paper = f32(paper_controller("proposed", model=robot))
    steps_paper = int(round(duration / float(paper.dt)))
    held_exact = exact_loss if held_dist == dist else make_exact(held_dist, law, steps_law,
                                                                   unravel)
    paper_exact = make_exact(held_dist, paper_law(paper, validate=False), steps_paper,
                             lambda v: v)
    n_loss = args.batch if quick else args.batch * max(1, -(-64 // args.batch))
    loss_batches = [jnp.arange(a, a + args.batch) for a in range(0, n_loss, args.batch)]

    def held_loss(fn, v):
        return float(np.mean([float(fn(v, b, held_seed)) for b in loss_batches]))

    held_out_loss = {"initial": held_loss(held_exact, u0), "tuned": held_loss(held_exact, u),
                     "cma_es_best": held_loss(held_exact, cma_best),
                     "paper_proposed": held_loss(paper_exact, paper)}
    n_eval = 64 if quick else 1000
    group = f32(stack_params(law, [law.params, tuned.params, best.params]))  # one law, one vmap
    runs = [jax.jit(lambda idx, c=c: mc.run_chunk(idx, held_seed, held_dist, robot, c, args.plant,
                                                  duration=duration)[1])
            for c in (group, stack([paper]))]
    outcomes = {}
    for a in range(0, n_eval, 512):
        idx = jnp.arange(a, min(a + 512, n_eval))
        parts = [run(idx) for run in runs]
        for k2 in parts[0]._fields:
            outcomes.setdefault(k2, []).append(
                np.concatenate([np.asarray(getattr(o, k2)) for o in parts], axis=1))
    outcomes = {k2: np.concatenate(v) for k2, v in outcomes.items()}
    held_out = mc.summarize(outcomes, list(HELD_OUT_NAMES))

    first_batch = jnp.arange(0, args.batch)  # the examples of step 0 (in quick mode: every step)
    first_batch_losses = {"initial": float(exact_loss(u0, first_batch, args.seed)),
                          "tuned": float(exact_loss(u, first_batch, args.seed)),
                          "cma_es_best": float(exact_loss(cma_best, first_batch, args.seed))}

    final_loss = next((h["loss"] for h in reversed(history) if h["loss"] is not None), None)
    frozen_path, frozen_reason = freeze_controller(
        args.out / "frozen_controller.json", tuned,
        {"source": f"experiments/tune.py --controller {spec} ({args.steps} steps, batch "
                   f"{args.batch})", "loss": final_loss, "seed": args.seed,
         "git_commit": git_commit()})
    summary = {
        "schema": GENERIC_SCHEMA, "version": 1, "config": config, "config_hash": digest,
        "controller": {"spec": spec, "name": law.name, "dt": law_dt},
        "training_wall_time_s": train_time, "history": history, "cma_es_history": cma_history,
        "skipped_steps": sum(bool(h["skipped"]) for h in history),
        "dropped_examples": sum(h.get("dropped_examples", 0) for h in history),
        "initial_params": config["controller_params"],
        "tuned_params": user_laws.params_json(tuned.params),
        "cma_es_best_params": user_laws.params_json(best.params),
        "tuned_u": np.asarray(u).tolist(),
        "held_out_distribution": {"plant": args.plant, "one_wheel_prob": held_dist.one_wheel_prob,
                                  "seed": held_seed, "samples": n_eval, "loss_examples": n_loss},
        "held_out": held_out, "held_out_exact_loss": held_out_loss,
        "first_batch_exact_loss": first_batch_losses,
        "frozen": frozen_path, "frozen_reason": frozen_reason,
        "provenance": provenance(),
    }
    atomic_write_json(args.out / "summary.json", summary)
    plot_loss_history(args.out, summary, f"{law.name}: gradient (smooth loss)")
    for name in HELD_OUT_NAMES:
        h = held_out[name]
        print(f"held-out {name:15s} survival {h['survival_rate']:.3f} {h['survival_wilson95']}  "
              f"task done {h['task_rate']:.3f} {h['task_wilson95']}  "
              f"exact loss {held_out_loss[name]:.5g}")
    print(f"exact loss on the first training batch: {first_batch_losses}")
    print("frozen: " + (frozen_path or f"none ({frozen_reason})"))
    print(f"wrote {args.out}/summary.json and loss_history.png")


def plot_loss_history(out, summary, label="gradient (smooth loss)"):
    """``DIR/loss_history.png``: the training loss per step, and against the simulation budget
    beside CMA-ES's best exact loss."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hist = summary["history"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    ax[0].plot([h["step"] for h in hist], [h["loss"] for h in hist], label=label)
    ax[0].set(xlabel="optimiser step", ylabel="batch loss", title="Loss history")
    ax[1].plot([h["env_steps"] for h in hist], [h["loss"] for h in hist], label="gradient (smooth)")
    ch = summary["cma_es_history"]
    ax[1].plot([c["env_steps"] for c in ch], [c["best_loss"] for c in ch], label="CMA-ES best (exact)")
    ax[1].set(xlabel="simulated env-steps", ylabel="batch loss", xscale="log",
              title="Same simulation budget")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend()
    fig.tight_layout()
    fig.savefig(out / "loss_history.png", dpi=110)
    plt.close(fig)


def plots(out, summary, exact_loss, u, quick, seed, n_examples):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plot_loss_history(out, summary)

    n = 3 if quick else 7
    etas = np.geomspace(0.03, 0.5, n)
    alphas = np.linspace(0.3, 0.99, n)
    idx = jnp.arange(30_000, 30_000 + n_examples)
    grid = np.zeros((n, n))
    for i, a in enumerate(alphas):
        for j, e in enumerate(etas):
            p = u._replace(log_eta=jnp.log(jnp.float32(e)),
                           alpha_raw=jnp.asarray(np.log(np.expm1(-np.log(a))), jnp.float32))
            grid[i, j] = float(exact_loss(p, idx, seed))
    fig, ax = plt.subplots(figsize=(6, 4.5))
    im = ax.pcolormesh(etas, alphas, grid, shading="nearest", cmap="viridis")
    fig.colorbar(im, label="exact loss (tuned gains)")
    ax.plot(summary["paper"]["eta_threshold"], min(summary["paper"]["alpha"], 0.99), "r*", ms=12,
            label="paper (α = 1)")
    ax.plot(summary["tuned"]["eta_threshold"], summary["tuned"]["alpha"], "w^", ms=10, label="tuned")
    ax.set(xscale="log", xlabel="η*", ylabel="α", title="Exact-controller loss landscape")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%.2g"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xticks([0.03, 0.05, 0.1, 0.2, 0.5])
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "landscape_eta_alpha.png", dpi=110)
    plt.close(fig)


def plot_scenarios(out, robot, paper, tuned, duration):
    """The tuned controller in the paper's four scenarios (analytic full model), next to the paper's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twipjax import sim
    from twipjax.scenarios import SCENARIOS, paper_scenario

    # one compile for all eight runs: every scenario has the same shapes
    run = jax.jit(lambda d, c: sim.simulate("full", d.initial_state, d.reference, robot,
                                            d.surface, c))
    fig, axes = plt.subplots(2, len(SCENARIOS), figsize=(4.2 * len(SCENARIOS), 6), squeeze=False)
    for j, name in enumerate(SCENARIOS):
        data, info = paper_scenario(name, robot, duration=duration)
        data = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32)
                            if jnp.asarray(x).dtype.kind == "f" else x, data)
        for label, c in (("paper", paper), ("tuned", tuned)):
            traj = run(data, c)
            t = np.asarray(traj.t)
            axes[0, j].plot(t, np.degrees(np.asarray(traj.pitch)), label=label)
            axes[1, j].plot(t, np.asarray(traj.v), label=label)
        axes[1, j].plot(t, np.asarray(traj.v_ref), "k:", label="V_ref")
        for x0, x1, _ in info.ice:
            axes[0, j].set_title(f"{name} (ice {x0:g}-{x1:g} m)")
        if not info.ice:
            axes[0, j].set_title(name)
        axes[0, j].set(ylabel="pitch (deg)")
        axes[1, j].set(ylabel="V (m/s)", xlabel="time (s)")
        for a in axes[:, j]:
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
    fig.suptitle("Proposed controller: paper parameters vs gradient-tuned (exact law, analytic model)")
    fig.tight_layout()
    fig.savefig(out / "scenarios_paper_vs_tuned.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
