"""Batched Monte-Carlo robustness study over friction, reference, robot and sensor uncertainty.

    python experiments/monte_carlo.py --samples N --out DIR [--scenario random|acceleration|...]
        [--controllers pid,mtte,proposed] [--controller module:object ...]
        [--robot robot.json] [--controller-params frozen.json]
        [--backend analytic] [--plant longitudinal|full] [--seed S] [--chunk-size C]
        [--distributions dist.json] [--set field=value ...] [--x64]
        [--coordinator HOST:PORT --num-processes N --process-id I]

One jit, ``vmap`` over the samples of a chunk, the chunk's index array sharded over all local
devices (``jax.sharding``). Each finished chunk is written atomically (temporary file, fsync,
rename) to ``DIR/chunks/`` with a SHA-256 of its arrays; running the same command again resumes
after the last finished chunk, bit-identically however often the run was killed (a test SIGKILLs
it at random moments). A chunk that is truncated, damaged or of the wrong length is reported and
recomputed, never used; a damaged ``run.json`` is refused with a message. At the end: ``DIR/summary.json``
(survival and the task outcome, each with Wilson 95 % intervals, quantiles, env-steps/s, the
resolved configuration; the task is defined in :mod:`twipjax.optimize.outcomes`),
``DIR/samples.npz`` (sampled parameters and per-sample outcomes) and two figures.

``--controller module:object`` (repeatable; ``experiments/_controllers.py``) adds a user law (a
:class:`twipjax.control.interface.Controller`, at its default parameters and temperature 0) to
the study under its ``name``, after the paper's laws that ``--controllers`` selects (which may
then be empty, ``--controllers ""``). A name that two laws share, or that is pid, mtte or
proposed, is refused before anything runs, as is a spec that does not load. The paper's laws run
in one ``vmap`` as without the flag (their results are the same bits); each user law runs in a
program of its own over the same samples, and its outcomes are further columns of every chunk,
of samples.npz and of summary.json's ``controllers``. The resolved configuration records each
law's spec, name, period and parameters (``user_controllers``) and lists every name in
``controllers`` (the paper's first, in ``controller_params``' order), so resuming with other
``--controller`` flags is refused as a different configuration. summary.json's ``steps`` is then
the first law's and ``steps_per_controller`` gives each law's.

Chunk sizing: a chunk holds ``min(--chunk-size, --samples)`` samples rounded up to the next
multiple of LANES (32) × the local device count, so that every device gets a multiple of LANES
(e.g. 100 samples on one device or on four: one chunk of 128; 5000 samples with --chunk-size
4096 on one device: two chunks of 4096). Sample ``i`` is drawn from its own key
``fold_in(PRNGKey(seed), i)`` and every device's share is a LANES multiple, so the results are
bit-identical whatever --chunk-size and the device count. The padding samples beyond --samples
are simulated and dropped: they count neither in the progress bar's live survival (postfix ``n``:
samples counted so far) nor in the summary, which therefore agree exactly at the end. The chunk
size is recorded in ``DIR/run.json``: chunk files are indexed by chunk number, so resuming into
DIR with a different chunk size (another --chunk-size, or a device count that rounds it
differently) is refused.

summary.json, beside the per-controller statistics (``controllers``, over the first --samples
samples): ``samples`` (the requested count), ``simulated_samples`` (what the chunks simulated,
padding included, over all chunks), ``chunk_size`` and ``chunks`` (the layout), ``steps`` (control
periods per run: --duration / the controllers' ``dt``, 1 ms by default), ``env_steps`` (this
invocation's simulated samples, padding included, × controllers × steps; 0 when every chunk was
already on disk), ``env_steps_per_s`` (``env_steps`` per second of run time, compile included in
the first chunk; null when this invocation simulated nothing), ``run_time_s`` (that run time),
``wall_time_s`` (the whole invocation), ``peak_host_rss_mb`` (the process's peak resident memory,
10⁶ bytes), ``devices``, ``config``, ``config_hash`` and ``provenance``.

Across processes and hosts (``experiments/_multiprocess.py``: the three flags, or a detected
SLURM / Open MPI / Kubernetes job): chunk ``c`` belongs to process ``c mod N`` and each process
runs its chunks on its local devices, so a sample's outcome is the same bits for any number of
processes with the same local device count (the chunk layout in ``run.json`` must match). DIR
must be one shared filesystem. Process 0 checks or writes ``run.json``; the others then check
it against their own configuration and layout, and any process's error stops all of them. Each
process checks its own chunks on disk and computes the missing ones (a resume after any process,
or all, were killed); after a barrier, process 0 reads every chunk back from disk, each checked
against its SHA-256, and writes summary.json, samples.npz and the figures once. Its
``env_steps`` sums every process's new samples and ``run_time_s`` is the longest process's run
time; ``processes`` (N) and the global ``devices`` are recorded only when N > 1.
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
import _controllers as user_laws  # noqa: E402
import _multiprocess as mpr  # noqa: E402
from _common import (  # noqa: E402
    load_robot,
    provenance,
    read_npz_with_digest,
    write_npz_with_digest,
)
from _results import COMMITTED, add_check_argument, check  # noqa: E402

from twipjax.control.controller import MODES, paper_controller, params_from_frozen  # noqa: E402
from twipjax.control.frozen import FrozenController  # noqa: E402
from twipjax.control.interface import stack_params  # noqa: E402
from twipjax.jsonio import (  # noqa: E402
    atomic_write_json,
    atomic_write_text,
    read_json,
    verify_checksum,
    with_checksum,
)
from twipjax.optimize import monte_carlo as mc  # noqa: E402
from twipjax.optimize.multiprocess import process_chunks  # noqa: E402
from twipjax.scenarios import stack  # noqa: E402
from twipjax.sim import Summary, task_definition  # noqa: E402

SCHEMA = "twipjax.monte_carlo"
LANES = 32


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--samples", type=int, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scenario", default="random", choices=mc.SCENARIOS)
    ap.add_argument("--controllers", default="pid,mtte,proposed",
                    help="the paper's laws to run, comma-separated (empty with --controller: "
                         "only the user laws)")
    user_laws.add_argument(ap, "one more entry of the study under its name (repeatable)")
    ap.add_argument("--robot", default=None, help="robot JSON (twipjax.robot schema)")
    ap.add_argument("--controller-params", default=None,
                    help="frozen_controller.json: replaces the paper's parameters (its mode is kept "
                         "only if it is among --controllers)")
    ap.add_argument("--backend", default="analytic", choices=("analytic", "mjx"),
                    help="analytic twipjax models, or MuJoCo MJX (slow on CPU)")
    ap.add_argument("--plant", default=None, choices=("longitudinal", "full"),
                    help="analytic plant; default: longitudinal, or full when ice may lie under "
                         "one wheel. --plant full puts the ice under one wheel in half the samples "
                         "(one_wheel_prob 0.5) unless one_wheel_prob is set")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk-size", type=int, default=4096,
                    help="most samples per jit call; the chunk is min(--chunk-size, --samples) "
                         "rounded up to LANES (32) per device × the device count")
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--distributions", default=None, help="JSON object of distribution overrides")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override one distribution field, e.g. --set ice_mu_s=[0.1,0.2]")
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--max-chunks", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--no-figures", action="store_true")
    add_check_argument(ap, COMMITTED / "monte_carlo" / "summary.json")
    mpr.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.samples <= 0 or args.chunk_size <= 0:
        ap.error("--samples and --chunk-size must be positive")
    mpr.validate(ap, args)
    if not any(c.strip() for c in args.controllers.split(",")) and not args.controller:
        ap.error("--controllers: no controller selected (name some of pid,mtte,proposed, or add "
                 "--controller module:object)")
    user_laws.check_syntax(args.controller)
    return args


def resolve(args, users=()):
    """``(config, dist, robot, ctrls)``: ``ctrls`` the paper's laws stacked (None when
    --controllers selects none); ``users`` the loaded ``[(spec, Controller)]`` of --controller."""
    overrides = {}
    if args.distributions:
        doc = read_json(args.distributions)
        if not isinstance(doc, dict):
            raise ValueError(f"{args.distributions}: expected a JSON object of distribution fields")
        overrides.update(doc)
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        try:
            overrides[name.strip()] = json.loads(value)
        except (json.JSONDecodeError, RecursionError) as e:
            raise ValueError(f"--set {item[:60]!r}: value is not JSON ({str(e)[:80]})") from None
    if args.plant == "full" and "one_wheel_prob" not in overrides:
        overrides["one_wheel_prob"] = mc.FULL_PLANT_ONE_WHEEL_PROB  # the full plant's own scenario
    dist = mc.distributions_from_dict(overrides)
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    for n in names:
        if n not in MODES:
            raise ValueError(f"--controllers: unknown controller {n!r}; expected {sorted(MODES)}")
    if not names and not users:
        raise ValueError("--controllers: no controller selected (name some of "
                         f"{sorted(MODES)}, or add --controller module:object)")
    plant = args.plant or ("full" if (dist.one_wheel_prob > 0 or args.scenario == "solo_wheel")
                           else "longitudinal")
    if args.backend == "mjx":
        plant = "mjx"
    if plant == "longitudinal" and (dist.one_wheel_prob > 0 or args.scenario == "solo_wheel"):
        raise ValueError("ice under one wheel needs --plant full")
    robot = load_robot(args.robot)
    frozen = FrozenController.load(args.controller_params).config if args.controller_params else None
    ctrls = []
    for n in names:
        ctrl = paper_controller(n, model=robot)
        if frozen is not None:
            ctrl = params_from_frozen(frozen, robot)._replace(mode=MODES[n])
        ctrls.append(ctrl)
    config = {
        "samples": args.samples, "scenario": args.scenario, "controllers": names,
        "backend": args.backend, "plant": plant, "seed": args.seed, "duration_s": args.duration,
        "dtype": "float64" if args.x64 else "float32",
        "task": task_definition(),
        "distributions": dist._asdict(), "robot": robot._asdict(),
        "controller_params": [{k: (np.asarray(v).tolist() if k != "model" else None)
                               for k, v in c._asdict().items()} for c in ctrls],
        "controller_params_file": args.controller_params,
    }
    if users:  # only then: a run without --controller keeps its configuration (and hash)
        config["controllers"] = names + [c.name for _, c in users]
        config["user_controllers"] = user_laws.describe(users)
    return config, dist, robot, (stack(ctrls) if ctrls else None)


def chunk_layout(samples: int, chunk_size: int, n_devices: int, lanes: int = LANES):
    """``(per_device, chunk, n_chunks)``: the chunk is ``min(chunk_size, samples)`` rounded up to
    the smallest multiple of ``lanes`` per device × ``n_devices``; ``n_chunks`` cover ``samples``."""
    if min(samples, chunk_size, n_devices, lanes) <= 0:
        raise ValueError("samples, chunk_size, n_devices and lanes must be positive")
    requested = min(chunk_size, samples)
    per_device = -(-requested // (n_devices * lanes)) * lanes
    chunk = per_device * n_devices
    return per_device, chunk, -(-samples // chunk)


def counts(outcomes: dict, names: list[str], valid: int) -> np.ndarray:
    """(2, C): survivors and task outcomes per controller among the first ``valid`` samples of a
    chunk's outcomes (keyed by Summary field), counted exactly as :func:`mc.summarize` counts them
    for summary.json."""
    stats = mc.summarize({k: np.asarray(v)[:valid] for k, v in outcomes.items()}, names)
    return np.array([[stats[n]["survived"] for n in names], [stats[n]["task_done"] for n in names]],
                    dtype=np.int64)


def live_postfix(names, counted, seen):
    """The progress bar's live figures: each law's survival and task done, ``survival/task``, over
    the ``seen`` requested samples so far (``counted``: :func:`counts` summed)."""
    return {"n": seen, **{n: f"{s / seen:.3f}/{t / seen:.3f}"
                          for n, s, t in zip(names, *counted)}}


def config_hash(config):
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_chunk(path: Path, params, outcomes):
    """Write one chunk atomically, with a SHA-256 of its arrays (checked when it is read back)."""
    write_npz_with_digest(path, {**{f"param_{k}": np.asarray(v) for k, v in params._asdict().items()},
                                 **{f"out_{k}": np.asarray(v) for k, v in outcomes._asdict().items()}})


def load_chunk(path: Path, rows: int) -> dict:
    """A finished chunk's arrays; ``ValueError`` if it is damaged or not ``rows`` samples long."""
    arrays = read_npz_with_digest(path)
    if "out_fell" not in arrays:
        raise ValueError(f"{path}: not a Monte-Carlo chunk (no outcomes)")
    missing = [f for f in Summary._fields if f"out_{f}" not in arrays]
    if missing:
        raise ValueError(f"{path}: lacks the outcome {missing[0]!r} (an older chunk layout)")
    if arrays["out_fell"].shape[0] != rows:
        raise ValueError(f"{path}: holds {arrays['out_fell'].shape[0]} samples, expected {rows}")
    return arrays


def plot(dir_: Path, params, outcomes, names):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    survived = ~(outcomes["out_fell"] | outcomes["out_diverged"])
    task = survived & outcomes["out_task_done"]
    mu_k = params["param_ice_mu_k"]
    edges = np.linspace(mu_k.min(), mu_k.max() + 1e-9, 11)
    centres = 0.5 * (edges[1:] + edges[:-1])
    fig, ax = plt.subplots(figsize=(6, 4))
    for c, name in enumerate(names):
        rates, lo, hi, task_rates = [], [], [], []
        for a, b in zip(edges[:-1], edges[1:]):
            m = (mu_k >= a) & (mu_k < b)
            k, n = int(survived[m, c].sum()), int(m.sum())
            rates.append(k / n if n else np.nan)
            task_rates.append(task[m, c].mean() if n else np.nan)
            w = mc.wilson_interval(k, n)
            lo.append(w[0])
            hi.append(w[1])
        line, = ax.plot(centres, rates, "o-", label=f"{name} survival")
        ax.plot(centres, task_rates, "x:", color=line.get_color(), label=f"{name} task done")
        ax.fill_between(centres, lo, hi, alpha=0.15, color=line.get_color())
    ax.set(xlabel="ice kinetic friction μ_k", ylabel="rate", ylim=(0, 1.02),
           title="Survival (solid, Wilson 95 % bands) and task done (dotted) vs ice friction")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(dir_ / "survival_vs_mu_k.png", dpi=110)
    plt.close(fig)
    if "proposed" in names:
        c = names.index("proposed")
        start = params["param_patch_start"]
        xe = np.linspace(start.min(), start.max() + 1e-9, 9)
        grid = np.full((len(edges) - 1, len(xe) - 1), np.nan)
        for i in range(len(edges) - 1):
            for j in range(len(xe) - 1):
                m = ((mu_k >= edges[i]) & (mu_k < edges[i + 1]) & (start >= xe[j])
                     & (start < xe[j + 1]))
                if m.any():
                    grid[i, j] = survived[m, c].mean()
        fig, ax = plt.subplots(figsize=(6, 4.5))
        im = ax.imshow(grid, origin="lower", aspect="auto", vmin=0, vmax=1, cmap="viridis",
                       extent=(xe[0], xe[-1], edges[0], edges[-1]))
        fig.colorbar(im, label="survival rate")
        ax.set(xlabel="ice patch start X (m)", ylabel="ice kinetic friction μ_k",
               title="proposed: survival over (μ_k, patch start)")
        fig.tight_layout()
        fig.savefig(dir_ / "survival_heatmap_proposed.png", dpi=110)
        plt.close(fig)


def peak_host_rss_mb() -> float | None:
    """This process's peak resident memory in MB (10^6 bytes), None where unknown."""
    try:
        import resource
    except ImportError:  # not on POSIX
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB on Linux
    return kb * 1024 / 1e6 if sys.platform.startswith("linux") else kb / 1e6


def check_manifest(manifest: Path, out: Path, digest: str, chunk: int, layout: dict, config,
                   write: bool) -> None:
    """Refuse ``DIR/run.json`` if it describes another run or chunk layout (``SystemExit``);
    ``write``: write it when absent (process 0; the others only read it)."""
    mismatch = (f"; this invocation's chunk is {chunk} samples (--chunk-size "
                f"{layout['chunk_size_arg']} on {layout['devices']} device(s)). Chunk files are "
                f"indexed by chunk number, so resume with the same --chunk-size and device "
                f"count, or use another --out")
    if manifest.exists():
        try:
            previous = verify_checksum(read_json(manifest), str(manifest))
        except ValueError as e:
            raise SystemExit(f"{e}; cannot tell which run {out} holds: use another --out, or "
                             "delete it to start over") from None
        if previous.get("config_hash") != digest:
            raise SystemExit(f"{out} holds a run with a different configuration "
                             f"({previous.get('config_hash')} != {digest}); use another --out")
        before = previous.get("layout", {}).get("chunk_size")
        if before is not None and before != chunk:
            old = previous["layout"]
            raise SystemExit(f"{out} holds chunks of {before} samples (--chunk-size "
                             f"{old.get('chunk_size_arg')} on {old.get('devices')} device(s))"
                             + mismatch)
    elif write:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(manifest, with_checksum({"schema": SCHEMA + ".run", "version": 1,
                                                   "config_hash": digest, "config": config,
                                                   "layout": layout}))
    else:
        raise SystemExit(f"{manifest}: missing after process 0 checked it; is {out} one shared "
                         "filesystem for every process?")


def main(argv=None):
    t_start = time.time()
    args = parse_args(argv)
    cluster = mpr.start(args)  # before anything touches a JAX backend
    multi = cluster.num_processes > 1
    jax.config.update("jax_enable_x64", bool(args.x64))
    try:
        # the user laws are imported here, after the runtime started (a module may touch JAX)
        users = user_laws.load(args.controller, reserved=MODES)
        config, dist, robot, ctrls = resolve(args, users)
        error = None
    except SystemExit as e:  # a --controller that does not load: one line, no traceback
        if not multi:
            raise
        error = str(e)
    except ValueError as e:
        if not multi:
            raise
        error = f"ValueError: {e}"
    cluster.agree("mc/resolve", error)
    names = config["controllers"]
    ftype = jnp.float64 if args.x64 else jnp.float32
    # One program per law: the paper's laws share one vmap as without --controller (the same
    # bits), each user law has its own (a vmap runs one law with several parameter sets).
    groups = []  # (names, controllers with a leading controller axis)
    if ctrls is not None:
        ctrls = user_laws.cast_floats(ctrls, ftype)
        groups.append((names[: len(config["controller_params"])], ctrls))
    for _, c in users:
        groups.append(([c.name], user_laws.cast_floats(stack_params(c, [c.params]), ftype)))
    out = args.out
    chunks_dir = out / "chunks"
    digest = config_hash(config)
    manifest = out / "run.json"

    devices = jax.local_devices()
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    # Each device's share is padded to a multiple of LANES: XLA's CPU kernels then take the same
    # vector code path for every element, so a sample's result is bit-identical whatever the
    # chunk size and the device count (a ragged tail would use scalar code and differ in the
    # last bits). Padding samples beyond --samples are computed and dropped.
    per_device, chunk, n_chunks = chunk_layout(args.samples, args.chunk_size, len(devices))
    layout = {"chunk_size": chunk, "per_device": per_device, "devices": len(devices),
              "chunk_size_arg": args.chunk_size}
    # Process 0 checks (or writes) run.json; then the others check it against their own
    # configuration and layout. Any error stops every process.
    error = None
    if cluster.leader:
        try:
            check_manifest(manifest, out, digest, chunk, layout, config, write=True)
        except SystemExit as e:
            if not multi:
                raise
            error = str(e)
    cluster.agree("mc/manifest", error)
    if not cluster.leader:
        try:
            check_manifest(manifest, out, digest, chunk, layout, config, write=False)
        except SystemExit as e:
            error = str(e)
    cluster.agree("mc/manifest_checked", error)
    chunks_dir.mkdir(parents=True, exist_ok=True)
    group_steps = [int(round(args.duration / float(np.asarray(g.dt).reshape(-1)[0])))
                   for _, g in groups]  # as run_sample
    steps = group_steps[0]
    steps_per = {n: st for (ns, _), st in zip(groups, group_steps) for n in ns}
    steps_total = sum(len(ns) * st for (ns, _), st in zip(groups, group_steps))  # per sample
    programs = [jax.jit(lambda idx, g=g: mc.run_chunk(idx, args.seed, dist, robot, g,
                                                      config["plant"], args.scenario,
                                                      args.duration))
                for _, g in groups]

    def run(idx):
        """``(params, outcomes (chunk, C))``: every group's program, outcomes side by side."""
        parts = [program(idx) for program in programs]
        if len(parts) == 1:
            return parts[0]
        outs = [o for _, o in parts]
        return parts[0][0], outs[0]._replace(**{
            f: np.concatenate([np.asarray(getattr(o, f)) for o in outs], axis=1)
            for f in outs[0]._fields})
    mine = set(process_chunks(n_chunks, cluster.num_processes, cluster.process_id))

    def valid(ci):  # samples of chunk ci with index < --samples
        return min(chunk, args.samples - ci * chunk)

    # Every chunk of this process on disk is checked (SHA-256 of its arrays, its length) before
    # it is counted: a damaged one is reported and computed again, never used.
    done = []
    counted = np.zeros((2, len(names)), dtype=np.int64)  # survivors, task outcomes
    seen = 0
    for path in sorted(chunks_dir.glob("chunk_*.npz")):
        i = int(path.stem.split("_")[1])
        if i not in mine:
            continue
        try:
            z = load_chunk(path, chunk)
        except ValueError as e:
            print(f"{e}; recomputing chunk {i}")
            path.unlink()
            continue
        done.append(i)
        counted += counts({k[4:]: z[k] for k in z if k.startswith("out_")}, names, valid(i))
        seen += valid(i)
    bar = tqdm(total=len(mine), initial=len(done), unit="chunk",
               desc=f"monte_carlo[{cluster.process_id}]" if multi else "monte_carlo")
    if seen:
        bar.set_postfix(live_postfix(names, counted, seen))
    run_time = 0.0
    new_samples = 0
    for ci in sorted(mine):
        if ci in done:
            continue
        if args.max_chunks is not None and new_samples >= args.max_chunks * chunk:
            break
        idx = np.arange(ci * chunk, (ci + 1) * chunk, dtype=np.int32)
        idx_dev = jax.device_put(idx, sharding)
        t0 = time.time()
        params, outcomes = jax.block_until_ready(run(idx_dev))
        run_time += time.time() - t0
        save_chunk(chunks_dir / f"chunk_{ci:06d}.npz", params, outcomes)
        counted += counts(outcomes._asdict(), names, valid(ci))
        seen += valid(ci)
        new_samples += chunk
        bar.set_postfix(live_postfix(names, counted, seen))
        bar.update()
    bar.close()
    if not multi:
        finish(args, out, names, config, digest, devices, chunk, n_chunks, steps, new_samples,
               run_time, t_start, steps_per=steps_per if users else None,
               steps_total=steps_total)
        return
    # Every process's chunks are on disk (or it stopped early): process 0 reads them all back.
    cluster.publish(f"mc/work/{cluster.process_id}",
                    json.dumps({"new_samples": new_samples, "run_time_s": run_time}))
    cluster.barrier("mc/chunks")
    if not cluster.leader:
        cluster.barrier("mc/done")
        result = cluster.read("mc/result")
        if result:
            raise SystemExit(f"process 0 failed: {result}")
        print(f"process {cluster.process_id}: {len(mine) - len(done)} chunk(s) computed, "
              f"process 0 wrote {out}")
        return
    work = [json.loads(cluster.read(f"mc/work/{p}")) for p in range(cluster.num_processes)]
    result = ""
    try:
        finish(args, out, names, config, digest, jax.devices(), chunk, n_chunks, steps,
               sum(w["new_samples"] for w in work), max(w["run_time_s"] for w in work), t_start,
               processes=cluster.num_processes, steps_per=steps_per if users else None,
               steps_total=steps_total)
    except SystemExit as e:
        result = str(e) or "failed"
        raise
    finally:
        cluster.publish("mc/result", result)
        cluster.barrier("mc/done")


def finish(args, out, names, config, digest, devices, chunk, n_chunks, steps, new_samples,
           run_time, t_start, processes=1, steps_per=None, steps_total=None):
    """Read every chunk back from disk (each checked against its SHA-256) and write summary.json,
    samples.npz, the figures and DONE; only print how far it got if a chunk is still missing.
    ``steps_per``: {name: control periods per run}, recorded when user laws ran;
    ``steps_total``: the periods of one sample over every law (default: names × steps)."""
    chunks_dir = out / "chunks"
    finished = [i for i in (int(p.stem.split("_")[1]) for p in chunks_dir.glob("chunk_*.npz"))
                if i < n_chunks]
    if len(finished) < n_chunks:
        print(f"stopped after {len(finished)}/{n_chunks} chunks; run again to resume")
        return

    parts = []
    for i in range(n_chunks):
        try:
            parts.append(load_chunk(chunks_dir / f"chunk_{i:06d}.npz", chunk))
        except ValueError as e:  # damaged after it was checked above: refuse, never use it
            raise SystemExit(f"{e}; run the command again to recompute it") from None
    data = {k: np.concatenate([p[k] for p in parts])[: args.samples] for k in parts[0]}
    outcomes = {k[4:]: v for k, v in data.items() if k.startswith("out_")}
    stats = mc.summarize(outcomes, names)
    env_steps = new_samples * (len(names) * steps if steps_total is None else steps_total)
    summary = {
        "schema": SCHEMA, "version": 1, "controllers": stats,
        "samples": args.samples, "simulated_samples": n_chunks * chunk,
        "chunk_size": chunk, "chunks": n_chunks, "steps": steps,
        **({"steps_per_controller": steps_per} if steps_per is not None else {}),
        "env_steps": env_steps,
        "env_steps_per_s": (env_steps / run_time) if run_time > 0 and env_steps else None,
        "env_steps_per_s_note": "this invocation's simulated samples (padding included) × "
                                "controllers × steps per second of run time, compile included "
                                "in the first chunk",
        **({"processes": processes} if processes > 1 else {}),
        "devices": [str(d) for d in devices],
        "run_time_s": run_time,
        "wall_time_s": time.time() - t_start,
        "peak_host_rss_mb": peak_host_rss_mb(),
        "config": config, "config_hash": digest, "provenance": provenance(),
    }
    atomic_write_json(out / "summary.json", summary)
    write_npz_with_digest(out / "samples.npz", {"controllers": np.array(names), **data})
    if not args.no_figures:
        plot(out, data, data, names)
    for n in names:
        s = stats[n]
        lo, hi = s["survival_wilson95"]
        tlo, thi = s["task_wilson95"]
        print(f"{n:9s} survival {s['survival_rate']:.4f} [{lo:.4f}, {hi:.4f}]  task done "
              f"{s['task_rate']:.4f} [{tlo:.4f}, {thi:.4f}]  diverged {s['diverged']}")
    atomic_write_text(out / "DONE", "ok\n")
    print(f"wrote {out}/summary.json, samples.npz and figures")
    if args.check is not None:
        check(out / "summary.json", args.check)


if __name__ == "__main__":
    main()
