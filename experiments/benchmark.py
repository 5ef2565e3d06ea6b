"""Benchmarks: closed-loop throughput, gradient cost and controller latency, in one process.

    python experiments/benchmark.py --out DIR [--quick] [--host-devices N] [--unroll U]

``--host-devices N`` (CPU) splits the host into N XLA devices (``XLA_FLAGS=
--xla_force_host_platform_device_count=N``, set before JAX is imported) and shards every batch
over them; XLA:CPU does not spread one elementwise loop over the cores by itself, so on the
2-core machine N = 2 is what uses both cores. On a GPU the batch is sharded over all devices.

Everything is measured in this one process on this one machine, so the ratios hold on a noisy
machine. Compile (first call) and steady state (the best of ``--repeats`` later calls) are
reported separately. ``DIR/benchmark.json`` holds every figure, the ratios, what was measured
(scenario, horizon, batch, dtype) and the machine. Flops and bytes per env-step come from XLA's
cost analysis of the compiled closed loop.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _host_devices(argv):
    """``--host-devices N`` from the command line (it must act before JAX is imported)."""
    for i, a in enumerate(argv):
        if a == "--host-devices" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--host-devices="):
            return a.split("=", 1)[1]
    return None


if __name__ == "__main__" and _host_devices(sys.argv[1:]):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_"
                               f"device_count={int(_host_devices(sys.argv[1:]))}").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import provenance  # noqa: E402

from twipjax import sim  # noqa: E402
from twipjax.control.c_export import c_header  # noqa: E402
from twipjax.control.controller import Reference, paper_controller  # noqa: E402
from twipjax.control.frozen import FrozenController  # noqa: E402
from twipjax.dynamics import full, longitudinal  # noqa: E402
from twipjax.dynamics.params import paper_robot  # noqa: E402
from twipjax.dynamics.surface import ICE, Patch, make_surface  # noqa: E402
from twipjax.jsonio import atomic_write_json, read_json  # noqa: E402
from twipjax.optimize import monte_carlo as mc  # noqa: E402
from twipjax.optimize import tuning as tu  # noqa: E402

# Published peaks for the roofline line (dense fp32 without tensor cores, HBM bandwidth),
# matched against jax's device_kind by substring, most specific first
GPU_PEAKS = (
    ("H100 80GB HBM3", (67e12, 3.35e12)),  # H100 SXM5
    ("H100 PCIe", (51e12, 2.0e12)),
    ("H200", (67e12, 4.8e12)),
)


def machine():
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpus = [d.device_kind for d in jax.devices() if d.platform == "gpu"]
    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpus[0] if gpus else None,
            "jax_backend": jax.default_backend(), "devices": len(jax.devices())}


def timed(fn, *args, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best


def cost(fn, *args):
    try:
        analysis = fn.lower(*args).compile().cost_analysis()
        if isinstance(analysis, list):
            analysis = analysis[0]
        return float(analysis.get("flops", float("nan"))), float(analysis.get("bytes accessed",
                                                                               float("nan")))
    except Exception:  # cost analysis is best effort
        return float("nan"), float("nan")


def closed_loop(plant, batch, steps, ctrl, robot, surface, unroll=1):
    """A jitted batched closed loop (proposed controller, sensors, plant) over ``steps`` periods."""
    if plant == "longitudinal":
        init = longitudinal.rolling_state(robot)
    elif plant == "full":
        init = full.rolling_state(robot)
    else:
        from twipjax.dynamics import mjx_plant

        init = mjx_plant.rolling_state(robot, surface=surface)
    mu = jnp.linspace(0.05, 0.3, batch, dtype=jnp.result_type(float))

    def one(mu_k):
        s = surface._replace(patch_mu_k=surface.patch_mu_k.at[0].set(mu_k),
                             patch_mu_s=surface.patch_mu_s.at[0].set(2 * mu_k))
        ref = lambda t: Reference(jnp.where(t < 0.3 * steps * 1e-3, 1.0, 2.0), 0.0 * t)  # noqa: E731
        return sim.simulate_summary(plant, init, ref, steps, robot, s, ctrl,
                                    unroll=unroll).max_abs_pitch

    devices = jax.devices()
    if len(devices) > 1 and batch % len(devices) == 0:  # one shard of the batch per device
        mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
        mu = jax.device_put(mu, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch")))
    return jax.jit(jax.vmap(one)), (mu,)


def bench_closed_loop(plant, batches, steps, repeats, unroll=1):
    robot = paper_robot()
    ctrl = jax.tree.map(lambda x: jnp.asarray(x) if np.asarray(x).dtype.kind in "iub"
                        else jnp.asarray(x, jnp.result_type(float)), paper_controller("proposed"))
    surface = make_surface([Patch(0.5, 3.0, *ICE)])
    rows = []
    for b in batches:
        fn, args = closed_loop(plant, b, steps, ctrl, robot, surface, unroll)
        first, best = timed(fn, *args, repeats=repeats)
        # the cost analysis counts a loop body once; an unrolled body (plus its remainder loop)
        # holds several periods, so per-env-step figures are only reported for unroll 1
        flops, nbytes = cost(fn, *args) if unroll == 1 else (float("nan"), float("nan"))
        env_steps = b * steps
        n_dev = len(jax.devices()) if b % len(jax.devices()) == 0 else 1
        # XLA's cost analysis counts a scan body once: per env-step = total / batch
        rows.append({"plant": plant, "batch": b, "steps": steps, "unroll": unroll,
                     "compile_and_first_s": first,
                     "steady_s": best, "env_steps_per_s": env_steps / best,
                     "devices": n_dev,
                     # a sharded program is compiled per device: its cost covers b / devices envs
                     "flops_per_env_step": flops / (b / n_dev),
                     "bytes_per_env_step": nbytes / (b / n_dev)})
        print(f"{plant:12s} batch {b:7d} unroll {unroll}: {env_steps / best:.3e} env-steps/s "
              f"(compile+first {first:.1f} s)", flush=True)
    return rows


@functools.lru_cache(maxsize=None)
def tuning_loss_programs(plant="longitudinal", steps=1000, remat=False, seed=0):
    """``(forward, value_and_grad, exact)``, jitted, of the tuning loss of the paper's proposed
    controller on ``plant`` over a ``steps``-period compiled horizon. ``forward`` and
    ``value_and_grad`` are the smooth loss as functions of ``(u, indices, horizon, temperature,
    friction_temperature)`` (all traced); ``exact(u, indices)`` is the exact law (T = 0 and
    friction 0, static) over the whole horizon.

    One triple per (plant, steps, remat, Monte-Carlo seed), shared by :func:`bench_gradient` and
    :func:`bench_tuning`, so a program they both run (``--quick``) is compiled once."""
    robot = paper_robot()
    ft = jnp.result_type(float)
    base = jax.tree.map(lambda x: jnp.asarray(x) if np.asarray(x).dtype.kind in "iub"
                        else jnp.asarray(x, ft), paper_controller("proposed"))
    fields = tu.FULL_FIELDS if plant == "full" else tu.PAPER_FIELDS

    def loss(u, idx, horizon, temperature, friction_temperature):
        return tu.batch_loss(u, idx, base, seed, mc.Distributions(), robot, steps, horizon,
                             temperature, friction_temperature, remat=remat, fields=fields,
                             plant=plant)

    def exact(u, idx):
        return loss(u, idx, steps, 0.0, 0.0)

    return jax.jit(loss), jax.jit(jax.value_and_grad(loss)), jax.jit(exact)


def bench_gradient(batch, steps, repeats, remat=False, plant="longitudinal"):
    """Forward and ``value_and_grad`` of the smooth tuning loss (T = 0.05, friction 0.01) on
    ``plant``; the full plant also differentiates the yaw gains (``tuning.FULL_FIELDS``)."""
    ft = jnp.result_type(float)
    u = jax.tree.map(lambda x: jnp.asarray(x, ft), tu.from_controller(paper_controller("proposed")))
    idx = jnp.arange(batch)
    fwd, grad, _ = tuning_loss_programs(plant, steps, remat, 0)
    f_first, f_best = timed(fwd, u, idx, steps, 0.05, 0.01, repeats=repeats)
    g_first, g_best = timed(grad, u, idx, steps, 0.05, 0.01, repeats=repeats)
    env = batch * steps
    print(f"gradient ({plant}, batch {batch}, remat {remat}): forward {env / f_best:.3e}, value_and_grad "
          f"{env / g_best:.3e} env-steps/s (ratio {g_best / f_best:.2f})", flush=True)
    return {"plant": plant, "batch": batch, "steps": steps, "remat": remat,
            "forward_env_steps_per_s": env / f_best,
            "grad_env_steps_per_s": env / g_best, "forward_compile_s": f_first,
            "grad_compile_s": g_first, "grad_over_forward_time": g_best / f_best}


def bench_tuning(quick, target_fraction, seed=0):
    """Wall time and env-steps for gradient tuning and for CMA-ES to reach a fixed exact loss.

    Both tune the paper's fields (gains, η*, α) from the paper's controller on the same training
    batches (indices ``k·B … (k+1)·B`` at iteration k) of the Monte-Carlo distributions, and are
    scored after every iteration by the *exact* loss (T = 0) on one fixed monitor batch. The
    target is ``target_fraction`` × the paper controller's monitor loss. The gradient method runs
    the smooth loss with tune.py's annealing, Adam (lr 0.05) and global-norm clipping; CMA-ES
    (``cma``, σ0 0.2, population 6) runs the exact loss and is scored at its distribution mean
    (``xfavorite``; its best sample is a best on one training batch). Monitor evaluations are
    not timed and not counted; compile time is excluded (each jitted function is warmed up).
    """
    import cma
    import optax
    from tune import schedules

    ft = jnp.result_type(float)
    u0 = jax.tree.map(lambda x: jnp.asarray(x, ft), tu.from_controller(paper_controller("proposed")))
    # quick: the shapes of the quick gradient benchmark, whose compiled value_and_grad it reuses
    batch, horizon = (8, 200) if quick else (16, 3000)
    max_grad_steps = 4 if quick else 60
    monitor_idx = jnp.arange(20_000, 20_000 + (batch if quick else 16))
    fields = tu.PAPER_FIELDS

    # positional arguments: lru_cache keys keyword calls apart
    _, vg, ex = tuning_loss_programs("longitudinal", horizon, False, seed)
    idx0 = jnp.arange(batch)
    jax.block_until_ready(vg(u0, idx0, horizon, 0.1, 0.02))
    jax.block_until_ready(ex(u0, idx0))
    jax.block_until_ready(ex(u0, monitor_idx))
    start = float(ex(u0, monitor_idx))
    target = target_fraction * start
    env_per_eval = batch * horizon

    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(0.05))
    u, state, wall, grad_hit, grad_curve = u0, opt.init(u0), 0.0, None, []
    for k in range(max_grad_steps):
        t, ft_, h = schedules(k, max_grad_steps, horizon, quick)
        t0 = time.perf_counter()
        loss, g = vg(u, jnp.arange(k * batch, (k + 1) * batch), h, t, ft_)
        u, state, _ = tu.safe_update(opt, loss, g, state, u)
        jax.block_until_ready(u)
        wall += time.perf_counter() - t0
        m = float(ex(u, monitor_idx))
        grad_curve.append({"env_steps": (k + 1) * env_per_eval, "wall_s": wall, "monitor": m})
        if grad_hit is None and m <= target:
            grad_hit = grad_curve[-1]
            break
    budget = 3 * max_grad_steps * env_per_eval
    es = cma.CMAEvolutionStrategy(tu.flatten(u0, fields), 0.2,
                                  {"popsize": 6, "seed": seed + 1, "verbose": -9})
    used, wall, gen, cma_hit, cma_curve = 0, 0.0, 0, None, []
    while used < budget:
        xs = es.ask()
        idx = jnp.arange(gen * batch, (gen + 1) * batch)
        t0 = time.perf_counter()
        fs = [float(ex(tu.unflatten(jnp.asarray(x, ft), fields, u0), idx)) for x in xs]
        es.tell(xs, [f if np.isfinite(f) else 1e6 for f in fs])
        wall += time.perf_counter() - t0
        used += len(xs) * env_per_eval
        gen += 1
        best = tu.unflatten(jnp.asarray(es.result.xfavorite, ft), fields, u0)  # the mean
        m = float(ex(best, monitor_idx))
        cma_curve.append({"env_steps": used, "wall_s": wall, "monitor": m})
        if m <= target:
            cma_hit = cma_curve[-1]
            break
    out = {"target_fraction_of_paper_loss": target_fraction, "paper_monitor_loss": start,
           "target_loss": target, "batch": batch, "horizon_periods": horizon,
           "monitor_examples": int(monitor_idx.shape[0]), "gradient_max_steps": max_grad_steps,
           "cma_es_budget_env_steps": budget,
           "gradient": {"reached": grad_hit is not None, "at": grad_hit, "curve": grad_curve},
           "cma_es": {"reached": cma_hit is not None, "at": cma_hit, "curve": cma_curve}}
    fmt = lambda h: f"{h['env_steps']:.3g} env-steps, {h['wall_s']:.1f} s" if h else "not reached"  # noqa: E731
    print(f"tuning to {target:.4g} ({target_fraction} x paper {start:.4g}): gradient {fmt(grad_hit)}; "
          f"CMA-ES {fmt(cma_hit)}", flush=True)
    return out


def bench_native(steps):
    try:
        import mujoco

        from twipjax.dynamics import mjx_plant
        from twipjax.dynamics.mujoco_native import NativeTwip
    except Exception as e:
        return {"skipped": f"mujoco unavailable: {e}"}
    robot = paper_robot()
    plant = NativeTwip(robot, make_surface([Patch(0.5, 3.0, *ICE)]))
    plant.reset(sink=mjx_plant.base_model()[2])
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(plant.model, plant.data)
    bare = steps / (time.perf_counter() - t0)
    plant.reset(sink=mjx_plant.base_model()[2])
    ctrl = FrozenController.paper("proposed")
    t0 = time.perf_counter()
    for _ in range(steps):
        s = plant.read()
        tl, tr = ctrl.step(1.0, 0.0, s["wheel_angle_left"], s["wheel_angle_right"], s["pitch"],
                           s["pitch_rate"], s["yaw_rate"], s["imu_ax"], s["imu_az"],
                           s["torque_left"], s["torque_right"])
        plant.step(tl, tr)
    loop = steps / (time.perf_counter() - t0)
    print(f"native MuJoCo: mj_step {bare:.3e} steps/s, with FrozenController {loop:.3e}", flush=True)
    return {"mj_step_steps_per_s": bare, "with_frozen_controller_steps_per_s": loop,
            "steps": steps}


def bench_latency(n):
    ctrl = FrozenController.paper("proposed")
    t0 = time.perf_counter()
    for k in range(n):
        ctrl.step(1.0, 0.0, 1e-4 * (k % 1000), 1e-4 * (k % 1000), 0.01 * (k % 100) / 100, 0.0, 0.0,
                  0.0, -9.81, 0.0, 0.0)
        if ctrl.fault:
            ctrl.reset()
    python_us = (time.perf_counter() - t0) / n * 1e6
    c_ns = None
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc:
        with tempfile.TemporaryDirectory() as d:
            Path(d, "twip_controller.h").write_text(c_header(ctrl.config))
            Path(d, "b.c").write_text(r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "twip_controller.h"
int main(void){ twip_state s; twip_inputs in = {0}; twip_outputs o; double acc = 0; long n = 5000000, k;
 struct timespec a, b; twip_reset(&s, 0, 0); in.imu_az = -9.81; in.v_ref = 1.0;
 clock_gettime(CLOCK_MONOTONIC, &a);
 for (k = 0; k < n; k++) { in.pitch = 0.01 * (double)(k % 100) / 100.0;
   in.wheel_angle[0] = in.wheel_angle[1] = 1e-4 * (double)(k % 1000);
   twip_step(&s, &in, &o); acc += o.torque[0]; if (o.fault) twip_reset(&s, 0, 0); }
 clock_gettime(CLOCK_MONOTONIC, &b);
 printf("%.3f %g\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / n, acc); return 0; }
""")
            subprocess.run([cc, "-std=c99", "-O2", str(Path(d, "b.c")), "-lm", "-o",
                            str(Path(d, "b"))], check=True)
            out = subprocess.run([str(Path(d, "b"))], capture_output=True, text=True, check=True)
            c_ns = float(out.stdout.split()[0])
    print(f"FrozenController.step {python_us:.2f} us; C twip_step {c_ns} ns", flush=True)
    return {"python_us_per_step": python_us, "c_ns_per_step": c_ns, "c_compiler": cc}


LATENCY_C = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "twip_controller.h"
#define NBINS 200000  /* 1 ns bins up to 200 us; longer calls are counted beyond the last bin */
static unsigned long long hist[NBINS], timer_hist[NBINS];
static long long since(const struct timespec *a, const struct timespec *b) {
    return (long long)(b->tv_sec - a->tv_sec) * 1000000000LL + (long long)(b->tv_nsec - a->tv_nsec);
}
static long long quantile(const unsigned long long *h, unsigned long long total, double q) {
    unsigned long long need = (unsigned long long)(q * (double)total), seen = 0; long long i;
    if (need < 1) need = 1;
    for (i = 0; i < NBINS; ++i) { seen += h[i]; if (seen >= need) return i; }
    return NBINS;
}
int main(int argc, char **argv) {
    long calls = argc > 1 ? atol(argv[1]) : 10000000L, k; int n, j = 0;
    double r[2], *rows, acc = 0.0; long long ns, worst = 0, timer_worst = 0; unsigned long long beyond = 0;
    twip_state s; twip_inputs in; twip_outputs o; struct timespec a, b;
    if (fread(&n, sizeof n, 1, stdin) != 1 || n < 1 || fread(r, sizeof r[0], 2, stdin) != 2) return 2;
    rows = malloc(sizeof(double) * 11 * (size_t)n);  /* set-up, before any timing */
    if (!rows || fread(rows, sizeof(double), 11 * (size_t)n, stdin) != 11 * (size_t)n) return 3;
    for (k = 0; k < 1000000; ++k) {  /* the timer's own cost: two clock reads back to back */
        clock_gettime(CLOCK_MONOTONIC, &a); clock_gettime(CLOCK_MONOTONIC, &b);
        ns = since(&a, &b); if (ns < NBINS) timer_hist[ns]++; if (ns > timer_worst) timer_worst = ns;
    }
    twip_reset(&s, (TWIP_REAL)r[0], (TWIP_REAL)r[1]);
    for (k = 0; k < calls; ++k) {
        const double *x = rows + 11 * j;
        in.v_ref = (TWIP_REAL)x[0]; in.yaw_rate_ref = (TWIP_REAL)x[1];
        in.wheel_angle[0] = x[2]; in.wheel_angle[1] = x[3];
        in.pitch = (TWIP_REAL)x[4]; in.pitch_rate = (TWIP_REAL)x[5]; in.yaw_rate = (TWIP_REAL)x[6];
        in.imu_ax = (TWIP_REAL)x[7]; in.imu_az = (TWIP_REAL)x[8];
        in.torque[0] = (TWIP_REAL)x[9]; in.torque[1] = (TWIP_REAL)x[10];
        clock_gettime(CLOCK_MONOTONIC, &a);
        twip_step(&s, &in, &o);
        clock_gettime(CLOCK_MONOTONIC, &b);
        ns = since(&a, &b);
        if (ns < NBINS) hist[ns]++; else beyond++;
        if (ns > worst) worst = ns;
        acc += (double)o.torque[0] + (double)o.fault;
        if (++j == n) { j = 0; twip_reset(&s, (TWIP_REAL)r[0], (TWIP_REAL)r[1]); }
    }
    {
    unsigned long long total = (unsigned long long)calls;
    printf("%ld %lld %lld %lld %lld %llu %lld %lld %.17g\n", calls, quantile(hist, total, 0.5),
           quantile(hist, total, 0.99), quantile(hist, total, 0.9999), worst, beyond,
           quantile(timer_hist, 1000000ULL, 0.5), timer_worst, acc);
    }
    free(rows);
    return 0;
}
"""
"""Times every ``twip_step`` call (``CLOCK_MONOTONIC`` around it) over ``argv[1]`` calls of a
recorded input sequence replayed in a loop (reset at each replay), into 1 ns histogram bins;
prints calls, median, p99, p99.99, max (ns), the count beyond the histogram, the timer pair's own
median and max, and a checksum that keeps the calls alive."""

ALLOCATORS = ("malloc", "calloc", "realloc", "free", "aligned_alloc", "posix_memalign",
              "valloc", "memalign", "alloca", "sbrk", "mmap")
"""Symbols a real-time step must not call."""


def realistic_inputs(duration=8.0, seed=0):
    """``(rows (n, 11), initial wheel rates (2,))``: what the proposed law read on the paper's
    acceleration ice under ``realistic_sensors()`` (full plant), in ``FrozenController.step``'s
    order; the latency benchmark replays it."""
    from twipjax.dynamics.sensors import realistic_sensors
    from twipjax.scenarios import paper_scenario

    robot = paper_robot()
    data, _ = paper_scenario("acceleration", robot, duration=duration)
    ctrl = paper_controller("proposed")
    traj = jax.jit(lambda: sim.simulate("full", data.initial_state, data.reference, robot,
                                        data.surface, ctrl, realistic_sensors(),
                                        jax.random.PRNGKey(seed)))()
    m = jax.tree.map(lambda x: np.asarray(x, np.float64), traj.measurement)
    rows = np.column_stack([np.asarray(traj.v_ref, np.float64),
                            np.asarray(traj.yaw_rate_ref, np.float64), m.encoder[:, 0],
                            m.encoder[:, 1], m.pitch, m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0],
                            m.imu_acc[:, 1], m.motor_torque[:, 0], m.motor_torque[:, 1]])
    return rows, np.asarray(data.initial_state.qd[5:7], np.float64)


def step_symbols(cc, header: str, directory: Path, real: str = "double") -> dict:
    """What the compiled step needs from outside: the undefined symbols of an object file holding
    ``twip_reset`` and ``twip_step`` (``nm -u``), whether any is an allocator, and the step's
    stack frame from ``-fstack-usage`` (bytes)."""
    d = Path(directory)
    (d / "twip_controller.h").write_text(header)
    (d / "step.c").write_text('#include "twip_controller.h"\n'
                              "void twip_step_export(twip_state *s, const twip_inputs *in, "
                              "twip_outputs *o) { twip_step(s, in, o); }\n"
                              "void twip_reset_export(twip_state *s) { twip_reset(s, 0, 0); }\n")
    flags = ["-DTWIP_REAL=float"] if real == "float" else []
    subprocess.run([cc, "-std=c99", "-O2", "-fstack-usage", *flags, "-c", str(d / "step.c"), "-o",
                    str(d / "step.o")], check=True, cwd=d)
    nm = shutil.which("nm")
    undefined = (sorted(line.split()[-1] for line in subprocess.run(
        [nm, "-u", str(d / "step.o")], capture_output=True, text=True, check=True).stdout.split("\n")
        if line.strip()) if nm else None)
    stack = None
    su = d / "step.su"
    if su.exists():
        for line in su.read_text().splitlines():
            if "twip_step_export" in line:
                stack = int(line.split("\t")[1])
    allocating = None if undefined is None else sorted(
        u for u in undefined if u.lstrip("_") in ALLOCATORS)
    return {"undefined_symbols": undefined, "allocators_called": allocating,
            "step_stack_bytes": stack}


def bench_latency_distribution(c_calls=10_000_000, python_calls=100_000, duration=8.0):
    """Latency distribution of one control period on realistic-sensor inputs (``duration`` s of
    them, replayed): the C step (double and float builds, ``c_calls`` timed calls each) and
    ``FrozenController.step`` (``python_calls``), median / p99 / p99.99 / max; and the allocation
    check of :func:`step_symbols`."""
    rows, rates = realistic_inputs(duration)
    ctrl = FrozenController.paper("proposed")
    ctrl.reset(*rates)
    times = np.empty(python_calls, np.int64)
    clock = time.perf_counter_ns
    py_rows = rows.tolist()  # Python floats, as a robot's loop reads them (not numpy scalars)
    j = 0
    for k in range(python_calls):
        row = py_rows[j]
        t0 = clock()
        ctrl.step(*row)
        times[k] = clock() - t0
        j += 1
        if j == len(rows):
            j = 0
            ctrl.reset(*rates)
    q = np.percentile(times, [50, 99, 99.99])
    out = {"inputs": f"paper acceleration ice, realistic_sensors(), proposed law, {duration:g} s "
                     f"({len(rows)} periods, replayed in a loop)",
           "python": {"calls": python_calls, "median_ns": float(q[0]), "p99_ns": float(q[1]),
                      "p99_99_ns": float(q[2]), "max_ns": int(times.max()),
                      "timer": "time.perf_counter_ns around each call"},
           "c": {}}
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc:
        header = c_header(ctrl.config)
        payload = np.int32(len(rows)).tobytes() + rates.tobytes() + np.ascontiguousarray(rows).tobytes()
        for real in ("double", "float"):
            with tempfile.TemporaryDirectory() as d:
                Path(d, "twip_controller.h").write_text(header)
                Path(d, "lat.c").write_text(LATENCY_C)
                flags = ["-DTWIP_REAL=float"] if real == "float" else []
                subprocess.run([cc, "-std=c99", "-O2", *flags, str(Path(d, "lat.c")), "-lm", "-o",
                                str(Path(d, "lat"))], check=True)
                res = subprocess.run([str(Path(d, "lat")), str(c_calls)], input=payload,
                                     capture_output=True, check=True)
                f = res.stdout.decode().split()
                out["c"][real] = {"calls": int(f[0]), "median_ns": int(f[1]), "p99_ns": int(f[2]),
                                  "p99_99_ns": int(f[3]), "max_ns": int(f[4]),
                                  "beyond_200us": int(f[5]), "timer_pair_median_ns": int(f[6]),
                                  "timer_pair_max_ns": int(f[7]),
                                  "timer": "clock_gettime(CLOCK_MONOTONIC) before and after each "
                                           "call; the timer pair's own cost is included"}
                out["c"][real]["allocation_check"] = step_symbols(cc, header, Path(d), real)
        out["c_compiler"] = cc
    for name, r in [("python", out["python"]), *out["c"].items()]:
        print(f"latency {name}: median {r['median_ns']:.0f} ns, p99 {r['p99_ns']:.0f}, "
              f"p99.99 {r['p99_99_ns']:.0f}, max {r['max_ns']} ns over {r['calls']} calls", flush=True)
    return out


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (recursively)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="under a minute on the CPU")
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-mjx", action="store_true")
    ap.add_argument("--max-batch", type=int, default=None)
    ap.add_argument("--tune-summary", default=None, help="summary.json of experiments/tune.py")
    ap.add_argument("--unroll", type=int, default=1, help="periods fused per scan iteration")
    ap.add_argument("--tune-target", type=float, default=0.8,
                    help="tuning-cost target: this fraction of the paper controller's exact loss")
    ap.add_argument("--skip-tuning", action="store_true")
    ap.add_argument("--skip-full", action="store_true", help="skip the full-model closed loop")
    ap.add_argument("--only-gradient", action="store_true", help="only the gradient-cost part")
    ap.add_argument("--skip-gradient", action="store_true", help="skip the gradient-cost part")
    ap.add_argument("--lon-batches", default=None, help="comma-separated longitudinal batches")
    ap.add_argument("--full-batches", default=None, help="comma-separated full-model batches")
    ap.add_argument("--grad-batches", default=None, help="comma-separated gradient batches")
    ap.add_argument("--host-devices", type=int, default=None,
                    help="CPU: split the host into N XLA devices and shard batches over them")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", bool(args.x64))
    gpu = jax.default_backend() == "gpu"
    steps = 200 if args.quick else 1000
    if args.quick:
        lon_batches, full_batches, mjx_batches = [1, 256], [16], [4]
    elif gpu:
        lon_batches = [1, 1024, 16384, 131072, 1048576, 4194304]
        full_batches, mjx_batches = [1, 1024, 16384, 131072], [1, 1024, 8192, 32768]
    else:
        lon_batches, full_batches, mjx_batches = [1, 64, 1024, 8192, 65536], [1, 64, 1024], [1, 64]
    if args.max_batch:
        lon_batches = [b for b in lon_batches if b <= args.max_batch]
    if args.lon_batches:
        lon_batches = [int(b) for b in args.lon_batches.split(",")]
    if args.full_batches:
        full_batches = [int(b) for b in args.full_batches.split(",")]
    mjx_steps = 100 if args.quick else 200
    results = {"schema": "twipjax.benchmark", "version": 1, "machine": machine(),
               "dtype": "float64" if args.x64 else "float32", "quick": args.quick,
               "scenario": "proposed controller, ideal sensors, 1 kHz; ice patch 0.5-3 m with "
                           "mu_k from 0.05 to 0.3 across the batch; V_ref 1 -> 2 m/s at 30 % of "
                           "the horizon", "provenance": provenance()}
    if args.only_gradient:
        lon_batches = lon_batches[:1]
        args.skip_full = args.skip_mjx = args.skip_tuning = True
    results["analytic_longitudinal"] = bench_closed_loop("longitudinal", lon_batches, steps,
                                                         args.repeats, args.unroll)
    results["analytic_full"] = [] if args.skip_full else bench_closed_loop(
        "full", full_batches, steps, args.repeats, args.unroll)
    if not args.skip_mjx:
        try:
            results["mjx"] = bench_closed_loop("mjx", mjx_batches, mjx_steps, args.repeats)
        except Exception as e:  # MJX missing on this machine
            results["mjx"] = {"skipped": f"{type(e).__name__}: {e}"}
    grad_batches = [8] if args.quick else ([32, 1024, 16384] if gpu else [32, 256])
    if args.grad_batches:
        grad_batches = [int(b) for b in args.grad_batches.split(",")]
    remats = (False,) if args.quick else (False, True)
    results["gradient_batches"] = [] if args.skip_gradient else [
        bench_gradient(b, steps, args.repeats, remat) for remat in remats for b in grad_batches]
    results["gradient"] = results["gradient_batches"][0] if results["gradient_batches"] else None
    if not (args.skip_full or args.skip_gradient):
        results["gradient_full"] = [bench_gradient(b, steps, args.repeats, remat, "full")
                                    for remat in remats for b in grad_batches]
    if not args.skip_tuning:
        results["tuning_to_fixed_loss"] = bench_tuning(args.quick, args.tune_target)
    results["native_mujoco"] = bench_native(2000 if args.quick else 20000)
    results["frozen_latency"] = bench_latency(20000 if args.quick else 200000)
    results["step_latency"] = bench_latency_distribution(
        *((100_000, 10_000, 2.0) if args.quick else (10_000_000, 100_000, 8.0)))
    if args.tune_summary:
        t = read_json(args.tune_summary)
        results["tuning"] = {
            "gradient_env_steps": t["history"][-1]["env_steps"],
            "gradient_wall_s": t["training_wall_time_s"],
            "cma_es_env_steps": t["cma_es_history"][-1]["env_steps"],
            "monitor_exact_loss": t["monitor_exact_loss"],
        }
    best = lambda rows: max(r["env_steps_per_s"] for r in rows) if isinstance(rows, list) else None  # noqa: E731
    lon = best(results["analytic_longitudinal"])
    fl = best(results["analytic_full"]) if results["analytic_full"] else None
    mj = best(results.get("mjx")) if not args.skip_mjx else None
    native = results["native_mujoco"].get("mj_step_steps_per_s")
    lat = results["frozen_latency"]
    results["ratios"] = {
        "analytic_longitudinal_over_mjx": (lon / mj) if mj else None,
        "analytic_full_over_mjx": (fl / mj) if mj and fl else None,
        "analytic_longitudinal_over_full": (lon / fl) if fl else None,
        "full_grad_over_forward_time": [g["grad_over_forward_time"]
                                        for g in results.get("gradient_full", [])] or None,
        "analytic_longitudinal_over_native_mujoco": (lon / native) if native else None,
        "grad_over_forward_time_per_env_step": (results["gradient"] or {}).get(
            "grad_over_forward_time"),
        "python_over_c_latency": (lat["python_us_per_step"] * 1e3 / lat["c_ns_per_step"])
        if lat["c_ns_per_step"] else None,
    }
    peaks = next((p for name, p in GPU_PEAKS if name in (results["machine"]["gpu"] or "")), None)
    if peaks:
        roof = []
        for r in results["analytic_longitudinal"] + results["analytic_full"]:
            roof.append({"plant": r["plant"], "batch": r["batch"],
                         "fraction_of_fp32_peak": r["env_steps_per_s"] * r["flops_per_env_step"] / peaks[0],
                         "fraction_of_bandwidth": r["env_steps_per_s"] * r["bytes_per_env_step"] / peaks[1]})
        results["roofline"] = {"fp32_peak_flops": peaks[0], "bandwidth_bytes_per_s": peaks[1],
                               "rows": roof}
    results["load_average_1_5_15_end"] = [round(x, 2) for x in os.getloadavg()]
    args.out.mkdir(parents=True, exist_ok=True)
    # JSON has no NaN: the unrolled rows' flops (and a failed cost analysis) are written as null
    atomic_write_json(args.out / "benchmark.json", _finite(results))
    print(f"ratios: {results['ratios']}")
    print(f"wrote {args.out}/benchmark.json")


if __name__ == "__main__":
    main()
