"""How the Monte-Carlo scales over processes and host devices on this machine.

    python experiments/mc_scaling.py --out benchmarks/mc_scaling_cpu.json [--samples 4096]
        [--duration 2] [--repeats 3]

Runs ``monte_carlo.py`` with the same samples in each layout (one process on one device; one
process over two host devices; two processes on localhost, ``--coordinator``; the same pinned to
one core each with ``taskset`` where it exists), after one warm-up run per layout into a shared
compilation cache, then ``--repeats`` rounds of every layout interleaved, so a change of machine
load hits every layout alike. Writes the wall time of every run (start to the last process's
exit) and ``summary.json``'s env-steps/s, their medians, the configuration and provenance into
``--out`` (JSON, atomically). The docs' scaling table is rendered from that file.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import provenance  # noqa: E402

from twipjax.jsonio import atomic_write_json, read_json  # noqa: E402

SCRIPT = Path(__file__).parent / "monte_carlo.py"
LAYOUTS = {
    "1 process, 1 device": {"processes": 1, "host_devices": 1, "pin": False},
    "1 process, 2 host devices": {"processes": 1, "host_devices": 2, "pin": False},
    "2 processes, 1 device each": {"processes": 2, "host_devices": 1, "pin": False},
    "2 processes, each pinned to one core": {"processes": 2, "host_devices": 1, "pin": True},
}
"""The layouts compared, by label."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def run_layout(layout: dict, out: Path, args, cache: str) -> tuple[float, float]:
    """(wall time s, env-steps/s) of one run of ``layout`` into the fresh folder ``out``."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": cache}
    env.pop("XLA_FLAGS", None)
    if layout["host_devices"] > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={layout['host_devices']}"
    base = [sys.executable, str(SCRIPT), "--samples", str(args.samples), "--chunk-size",
            str(args.chunk_size), "--duration", str(args.duration), "--seed", "0", "--no-figures",
            "--out", str(out)]
    n = layout["processes"]
    port = free_port()
    t0 = time.perf_counter()
    procs = []
    for i in range(n):
        cmd = base + (["--coordinator", f"localhost:{port}", "--num-processes", str(n),
                       "--process-id", str(i)] if n > 1 else [])
        if layout["pin"]:
            cmd = ["taskset", "-c", str(i % (os.cpu_count() or 1))] + cmd
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.PIPE, text=True))
    for p in procs:
        _, err = p.communicate(timeout=3600)
        if p.returncode != 0:
            raise SystemExit(f"a run failed ({layout}): {err[-2000:]}")
    wall = time.perf_counter() - t0
    return wall, float(read_json(out / "summary.json")["env_steps_per_s"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="the result JSON to write")
    ap.add_argument("--samples", type=int, default=4096)
    ap.add_argument("--chunk-size", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.samples < 1 or args.repeats < 1 or args.duration <= 0:
        ap.error("--samples and --repeats must be >= 1 and --duration > 0")
    layouts = {k: v for k, v in LAYOUTS.items() if not v["pin"] or shutil.which("taskset")}
    runs = {k: [] for k in layouts}
    with tempfile.TemporaryDirectory() as tmp:
        cache = str(Path(tmp) / "cache")
        for label, layout in layouts.items():  # warm-up: compile into the shared cache
            run_layout(layout, Path(tmp) / f"warm_{len(runs[label])}_{hash(label)}", args, cache)
        for r in range(args.repeats):
            for label, layout in layouts.items():
                wall, rate = run_layout(layout, Path(tmp) / f"run_{r}_{hash(label)}", args, cache)
                runs[label].append({"wall_s": wall, "env_steps_per_s": rate})
                print(f"{label:40s} round {r + 1}: {wall:6.1f} s, {rate:.3g} env-steps/s", flush=True)
    rows = [{"layout": label, **layouts[label], "runs": runs[label],
             "median_wall_s": statistics.median(x["wall_s"] for x in runs[label]),
             "median_env_steps_per_s": statistics.median(x["env_steps_per_s"] for x in runs[label])}
            for label in layouts]
    doc = {"schema": "twipjax.mc_scaling", "version": 1,
           "config": {"samples": args.samples, "chunk_size": args.chunk_size,
                      "duration_s": args.duration, "repeats": args.repeats, "controllers": 3,
                      "env_steps": args.samples * 3 * round(args.duration * 1000)},
           "rows": rows, "provenance": provenance()}
    atomic_write_json(args.out, doc)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
