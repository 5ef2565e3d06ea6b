"""Sensor tolerance study: survival against each sensor imperfection alone, before and after the
gyro wheel-rate reconstruction.

    python experiments/sensor_tolerance.py --out DIR [--quick] [--trials N] [--seed S]
        [--tuned frozen_controller.json] [--duration T] [--controller module:object ...]

For pid, mtte, proposed and the tuned controller (``--tuned``, default
``experiments/frozen_tuned/default.json`` when it exists), each with the wheel rate from the gyro
(the default law) and from the differentiated pitch (the earlier law), on the paper's ice
profiles (acceleration and deceleration; ice μ_s 0.2 / μ_k 0.1 at a random position, ±10 %
robot: :func:`twipjax.optimize.sensor_tolerance.paper_ice`), it measures survival and the task
outcome (upright, driven and tracked: :mod:`twipjax.optimize.outcomes`), each with Wilson 95 %
intervals, over ``--trials`` seeded examples per level of each channel of
:data:`twipjax.optimize.sensor_tolerance.CHANNELS`, all other sensors perfect; plus the combined
robot-ready target (pitch noise 5 mrad, gyro noise 0.02 rad/s, 1024-count encoders).

``--controller module:object`` (repeatable; ``experiments/_controllers.py``) adds a user law (a
:class:`twipjax.control.interface.Controller` at its default parameters) under its ``name``: one
curve per channel (its own measurement processing; no pitch-differenced twin), on the same
examples, in a program of its own per profile beside the paper's laws (whose results do not
change). Its name must differ from the paper's laws' and the tuned one's, and contain no ``/``.
tolerance.json lists it in ``controllers`` and records its spec and parameters in
``user_controllers``; the resume key of ``partial.json`` includes them.

The same example indices (common random numbers) serve every level and controller. One compile
per profile; the sensors are a traced argument. Each finished (profile, channel, level) is kept in
``DIR/partial.json`` (atomic), and a rerun resumes from it, but only a rerun of the same
configuration (seed, trials, duration, levels, robot and every controller's parameters, by
SHA-256): a ``partial.json`` of another configuration, e.g. left by a run before a change of the
robot defaults, is refused with a message instead of being mixed in; it is deleted once the
outputs are written. Outputs: ``DIR/tolerance.json``
(survival and task, intervals, and the cliffs of each: ``cliffs`` where survival and
``task_cliffs`` where the task outcome drops below 0.5), ``DIR/tolerance_curves.png`` and
``DIR/cliffs.md`` (both tables).
For both cores of a CPU, run with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).parent))
import _controllers as user_laws  # noqa: E402
from _common import f32, load_robot, provenance, repo_relative  # noqa: E402

from twipjax.control.controller import (  # noqa: E402
    MODES,
    WHEEL_RATE_SOURCES,
    paper_controller,
    params_from_frozen,  # noqa: E402
)
from twipjax.control.frozen import FrozenController  # noqa: E402
from twipjax.control.interface import stack_params  # noqa: E402
from twipjax.dynamics.params import robot_to_dict  # noqa: E402
from twipjax.jsonio import (  # noqa: E402
    atomic_write_json,
    atomic_write_text,
    checksum,
    read_json,
)
from twipjax.optimize import monte_carlo as mc  # noqa: E402
from twipjax.optimize import sensor_tolerance as st  # noqa: E402
from twipjax.scenarios import stack  # noqa: E402
from twipjax.sim import task_definition  # noqa: E402

SCHEMA = "twipjax.sensor_tolerance"
PROFILES = ("acceleration", "deceleration")
DEFAULT_TUNED = Path(__file__).parent / "frozen_tuned" / "default.json"
SOURCES = {"gyro": "", "pitch_difference": "/pitch_diff"}


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true", help="a few levels, 8 trials, 4 s (smoke test)")
    ap.add_argument("--trials", type=int, default=None, help="examples per level (default 64)")
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--tuned", default=None, help="frozen controller JSON of the tuned law")
    ap.add_argument("--duration", type=float, default=None, help="s (default 8, quick 4)")
    ap.add_argument("--robot", default=None)
    ap.add_argument("--no-figures", action="store_true")
    user_laws.add_argument(ap, "one more curve per channel under its name (repeatable)")
    args = ap.parse_args(argv)
    user_laws.check_syntax(args.controller)
    if args.trials is None:
        args.trials = 8 if args.quick else 64
    if args.duration is None:
        args.duration = 4.0 if args.quick else 8.0
    if args.trials <= 0 or args.duration <= 0:
        ap.error("--trials and --duration must be positive")
    return args


def controllers(robot, tuned_path):
    """{name: ControllerParams}: each base law with both wheel-rate reconstructions."""
    bases = {m: paper_controller(m, model=robot) for m in ("pid", "mtte", "proposed")}
    path = Path(tuned_path) if tuned_path else (DEFAULT_TUNED if DEFAULT_TUNED.exists() else None)
    if path is not None:
        bases["tuned"] = params_from_frozen(FrozenController.load(path).config, robot)
    out = {}
    for name, base in bases.items():
        for source, suffix in SOURCES.items():
            out[name + suffix] = base._replace(wheel_rate_source=WHEEL_RATE_SOURCES[source])
    return out, (str(path) if path else None)


def levels_of(quick):
    chans = {n: (st.QUICK_LEVELS[n] if quick else c.levels)
             for n, c in st.CHANNELS.items() if not quick or n in st.QUICK_LEVELS}
    return chans



def configuration_digest(args, ctrls, robot, chans, users=()) -> str:
    """SHA-256 of everything a finished cell depends on (the resume key of ``partial.json``)."""
    leaves = {n: [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(c)]
              for n, c in ctrls.items()}
    doc = {"seed": args.seed, "trials": args.trials, "duration": args.duration,
           "levels": {n: [float(v) for v in lv] for n, lv in chans.items()},
           "robot": robot_to_dict(robot), "controllers": leaves, "task": task_definition()}
    if users:  # only then: a run without --controller keeps its resume key
        doc["user_controllers"] = user_laws.describe(users)
    return checksum(doc)


def run_all(args, ctrls, robot, out, users=()):
    """Every (profile, channel, level) cell: ``(names, cells, chans)``; the paper's laws
    (``ctrls``) in one vmap, each user law (``users``, ``[(spec, Controller)]``) in its own."""
    paper_names = list(ctrls)
    names = paper_names + [c.name for _, c in users]
    groups = [f32(stack([ctrls[n] for n in paper_names]))]
    groups += [f32(stack_params(c, [c.params])) for _, c in users]
    chans = levels_of(args.quick)
    digest = configuration_digest(args, ctrls, robot, chans, users)
    partial_path = out / "partial.json"
    done = {}
    if partial_path.exists():
        partial = read_json(partial_path)
        if not isinstance(partial, dict) or partial.get("configuration_sha256") != digest:
            raise SystemExit(f"{partial_path} was written by a different configuration (seed, "
                             "trials, duration, levels, robot or controllers differ, e.g. after a "
                             "change of the code's defaults): delete it to start afresh, or use "
                             "another --out")
        done = partial["cells"]
    work = [(p, c, lv) for p in PROFILES for c, lvs in chans.items() for lv in lvs]
    work += [(p, "target", 0.0) for p in PROFILES]
    devices = jax.local_devices()
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    lanes = 32 * len(devices)
    padded = int(np.ceil(args.trials / lanes) * lanes)
    idx = jax.device_put(np.arange(padded, dtype=np.int32), sharding)
    runs = {(p, g): jax.jit(lambda i, s, p=p, stacked=stacked: mc.run_chunk(
                i, args.seed, st.paper_ice(p), robot, stacked, "longitudinal", p, args.duration,
                sensors=s)[1])
            for p in PROFILES for g, stacked in enumerate(groups)}
    bar = tqdm(total=len(work), initial=sum(_key(*w) in done for w in work), desc="tolerance",
               unit="level")
    for profile, channel, level in work:
        key = _key(profile, channel, level)
        if key in done:
            continue
        if channel == "target":
            sensors = st.channel_sensors("pitch_noise", st.TARGET["pitch_noise"])._replace(
                gyro_noise=st.TARGET["gyro_noise"], counts_per_rev=st.TARGET["counts_per_rev"])
        else:
            sensors = st.channel_sensors(channel, level)
        outs = [jax.block_until_ready(runs[profile, g](idx, f32(sensors)))
                for g in range(len(groups))]
        ok = np.concatenate([~(np.asarray(o.fell) | np.asarray(o.diverged))[: args.trials]
                             for o in outs], axis=1)
        task = ok & np.concatenate([np.asarray(o.task_done)[: args.trials] for o in outs], axis=1)
        done[key] = {"profile": profile, "channel": channel, "level": level,
                     "survived": ok.sum(axis=0).astype(int).tolist(),
                     "task_done": task.sum(axis=0).astype(int).tolist(), "trials": args.trials}
        atomic_write_json(partial_path, {"schema": SCHEMA + ".partial", "version": 3,
                                         "configuration_sha256": digest, "controllers": names,
                                         "cells": done})
        bar.set_postfix({"cell": f"{profile[:5]}/{channel}={level:g}",
                         "proposed": f"{ok[:, names.index('proposed')].mean():.2f}/"
                                     f"{task[:, names.index('proposed')].mean():.2f}"})
        bar.update()
    bar.close()
    return names, done, chans


def _key(profile, channel, level):
    return f"{profile}|{channel}|{level!r}"


def summarize(names, cells, chans, trials):
    """Pooled (both profiles) and per-profile survival and task done, Wilson intervals and the
    cliffs of each: ``(curves, cliffs, task_cliffs, target)``."""
    curves, cliffs, task_cliffs = {}, {}, {}
    n = trials * len(PROFILES)
    for channel, lvs in chans.items():
        curves[channel] = {}
        cliffs[channel] = {}
        task_cliffs[channel] = {}
        worse = st.CHANNELS[channel].worse_when
        for c, name in enumerate(names):
            pooled = [sum(cells[_key(p, channel, lv)]["survived"][c] for p in PROFILES)
                      for lv in lvs]
            pooled_task = [sum(cells[_key(p, channel, lv)]["task_done"][c] for p in PROFILES)
                           for lv in lvs]
            rate = [k / n for k in pooled]
            task_rate = [k / n for k in pooled_task]
            curves[channel][name] = {
                "levels": list(lvs), "survival": rate,
                "wilson95": [list(mc.wilson_interval(k, n)) for k in pooled],
                "task": task_rate,
                "task_wilson95": [list(mc.wilson_interval(k, n)) for k in pooled_task],
                "per_profile": {p: [cells[_key(p, channel, lv)]["survived"][c] / trials
                                    for lv in lvs] for p in PROFILES},
                "task_per_profile": {p: [cells[_key(p, channel, lv)]["task_done"][c] / trials
                                         for lv in lvs] for p in PROFILES},
            }
            first, interp = st.cliff(lvs, rate, worse)
            cliffs[channel][name] = {"first_failing_level": first, "interpolated": interp}
            first, interp = st.cliff(lvs, task_rate, worse)
            task_cliffs[channel][name] = {"first_failing_level": first, "interpolated": interp}
    target = {}
    for c, name in enumerate(names):
        target[name] = {}
        for p in PROFILES:
            cell = cells[_key(p, "target", 0.0)]
            k, j = cell["survived"][c], cell["task_done"][c]
            target[name][p] = {"survival": k / trials, "survived": k, "trials": trials,
                               "wilson95": list(mc.wilson_interval(k, trials)),
                               "task": j / trials, "task_done": j,
                               "task_wilson95": list(mc.wilson_interval(j, trials))}
    return curves, cliffs, task_cliffs, target


def cliff_table(names, cliffs):
    bases = [n for n in names if "/" not in n]
    head = "| channel (unit) | " + " | ".join(
        f"{b} (gyro / pitch diff.)" if b + SOURCES["pitch_difference"] in names else b
        for b in bases) + " |"
    rows = [head, "|" + "---|" * (len(bases) + 1)]

    for channel, per in cliffs.items():
        mildest = st.CHANNELS[channel].levels[0]

        def fmt(entry):
            v = entry["interpolated"]
            if v is None:
                return "none"
            return "falls at the mildest level" if entry["first_failing_level"] == mildest \
                else f"{v:.3g}"

        cells = [f"{fmt(per[b])} / {fmt(per[b + SOURCES['pitch_difference']])}"
                 if b + SOURCES["pitch_difference"] in per else fmt(per[b]) for b in bases]
        rows.append(f"| {channel} ({st.CHANNELS[channel].unit}) | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def plot(path, names, curves):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chans = list(curves)
    cols = 3
    rows = int(np.ceil(len(chans) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    colors = dict(zip([n for n in names if "/" not in n],
                      itertools.cycle(plt.rcParams["axes.prop_cycle"].by_key()["color"])))
    for ax, channel in zip(axes.flat, chans):
        for name in names:
            base = name.split("/")[0]
            c = curves[channel][name]
            x = np.arange(len(c["levels"]))
            lo, hi = np.array(c["wilson95"]).T
            style = "-" if "/" not in name else "--"
            ax.plot(x, c["survival"], style, marker="o", ms=3, color=colors[base],
                    label=name if "/" not in name else f"{base} (pitch diff.)")
            if "/" not in name:
                ax.fill_between(x, lo, hi, color=colors[base], alpha=0.12)
                ax.plot(x, c["task"], ":", marker="x", ms=3, color=colors[base],
                        label=f"{base} task done")
        ax.set_xticks(np.arange(len(c["levels"])))
        ax.set_xticklabels([f"{v:g}" for v in c["levels"]], rotation=45, fontsize=7)
        ax.axhline(0.5, color="grey", lw=0.6, ls=":")
        ax.set(title=f"{channel} ({st.CHANNELS[channel].unit})", ylim=(-0.02, 1.02),
               ylabel="survival / task done")
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(chans):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 6), fontsize=7)
    fig.suptitle("Survival on the paper's ice vs one sensor imperfection (solid: gyro ω, "
                 "dashed: pitch-differenced ω; Wilson 95 % bands); dotted: task done (gyro ω)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.02 + 0.025 * -(-len(labels) // 6), 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    robot = load_robot(args.robot)
    ctrls, tuned_path = controllers(robot, args.tuned)
    reserved = set(ctrls) | {n.split("/")[0] for n in ctrls} | {"pid", "mtte", "proposed", "tuned"}
    users = user_laws.load(args.controller, reserved=reserved, allow_slash=False)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    names, cells, chans = run_all(args, ctrls, robot, out, users)
    curves, cliffs, task_cliffs, target = summarize(names, cells, chans, args.trials)
    table = cliff_table(names, cliffs)
    task_table = cliff_table(names, task_cliffs)
    doc = {"schema": SCHEMA, "version": 1, "controllers": names, "trials_per_profile": args.trials,
           "profiles": list(PROFILES), "duration_s": args.duration, "seed": args.seed,
           "quick": args.quick, "tuned_file": repo_relative(tuned_path), "curves": curves,
           "cliffs": cliffs, "task_cliffs": task_cliffs, "task": task_definition(),
           "target": {"sensors": st.TARGET, "survival": target}, "wall_time_s": time.time() - t0,
           "modes": {n: int(ctrls[n].mode) for n in names if n in ctrls}, "mode_names": MODES,
           **({"user_controllers": user_laws.describe(users)} if users else {}),
           "provenance": provenance()}
    atomic_write_json(out / "tolerance.json", doc)
    atomic_write_text(out / "cliffs.md", "Survival below 0.5:\n\n" + table
                      + "\nTask done below 0.5:\n\n" + task_table)
    if not args.no_figures:
        plot(out / "tolerance_curves.png", names, curves)
    print("cliff (survival < 0.5, pooled over both profiles; gyro / pitch-differenced ω):")
    print(table)
    print("task cliff (task done < 0.5, pooled over both profiles):")
    print(task_table)
    for name in names:
        t = target[name]
        print(f"target sensors  {name:22s} " + "  ".join(
            f"{p} survival {t[p]['survival']:.3f} [{t[p]['wilson95'][0]:.3f}, "
            f"{t[p]['wilson95'][1]:.3f}] task {t[p]['task']:.3f} [{t[p]['task_wilson95'][0]:.3f}, "
            f"{t[p]['task_wilson95'][1]:.3f}]" for p in PROFILES))
    print(f"wrote {out}/tolerance.json, cliffs.md and figures ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
