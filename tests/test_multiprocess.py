"""Across processes: ``monte_carlo.py`` and ``tuning_benchmark.py`` as 2 CPU processes on
localhost (JAX's multi-controller runtime, gloo collectives), compared bit for bit with one
process; SIGKILL of one process, then of the whole job, and a resume; a wrong or duplicate
process id and an unreachable coordinator fail with a clear error in bounded time. The work
split itself (``twipjax.optimize.multiprocess``) is checked on its own first.

Every script shares the suite's compilation cache (``tests/conftest.py``); the runs are tiny
(8 chunks of 32 samples, 1 s, one controller).
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from twipjax.optimize import multiprocess as mp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from _common import read_npz_with_digest  # noqa: E402

MC_ARGS = ["--samples", "256", "--chunk-size", "32", "--duration", "1", "--controllers",
           "proposed", "--no-figures", "--seed", "11"]
CHUNKS = 8
TB_ARGS = ["--quick", "--plant", "longitudinal", "--methods", "pathwise,guided_es",
           "--budget-s", "1000", "--max-iterations", "2"]
NIGHTLY = os.environ.get("TWIPJAX_PROFILE", "ci") == "nightly"
HEARTBEAT_S = 4  # a killed process is noticed by the others after this long
BOUND_S = 90  # no failure may take longer than this


# --- the work split (pure) ---------------------------------------------------------------------

@pytest.mark.parametrize("n_chunks,n", [(0, 1), (1, 1), (7, 1), (7, 2), (8, 3), (2, 4), (9, 4)])
def test_every_chunk_has_exactly_one_owner(n_chunks, n):
    owned = [list(mp.process_chunks(n_chunks, n, p)) for p in range(n)]
    assert sorted(c for o in owned for c in o) == list(range(n_chunks))
    for p, o in enumerate(owned):
        assert o == [c for c in range(n_chunks) if c % n == p]


@pytest.mark.parametrize("rows,n", [(1, 1), (4, 1), (4, 2), (5, 2), (3, 4), (9, 4), (8, 8)])
def test_row_blocks_tile_the_rows_in_process_order(rows, n):
    block = mp.block_rows(rows, n)
    assert block == -(-rows // n) and block * n >= rows > (block - 1) * n
    blocks = [mp.row_block(rows, n, p) for p in range(n)]
    assert blocks[0][0] == 0 and blocks[-1][1] == rows
    for (_, b), (c, _) in zip(blocks, blocks[1:]):
        assert b == c  # contiguous, in order
    for a, b in blocks:
        assert 0 <= b - a <= block


def test_row_block_values():
    assert mp.block_rows(4, 2) == 2 and mp.block_rows(5, 2) == 3 and mp.block_rows(1, 3) == 1
    assert [mp.row_block(5, 2, p) for p in (0, 1)] == [(0, 3), (3, 5)]
    assert [mp.row_block(2, 3, p) for p in (0, 1, 2)] == [(0, 1), (1, 2), (2, 2)]
    assert mp.row_block(4, 1, 0) == (0, 4)


@pytest.mark.parametrize("n,p,msg", [(2, 2, "process_id 2 is outside 0..1 (num_processes 2)"),
                                     (2, -1, "process_id -1 is outside 0..1"),
                                     (0, 0, "num_processes must be at least 1, got 0"),
                                     (2, 1.0, "process_id must be an integer, got 1.0"),
                                     (True, 0, "num_processes must be an integer, got True"),
                                     (2, None, "process_id must be an integer, got None")])
def test_bad_process_ids_are_refused(n, p, msg):
    with pytest.raises(ValueError, match="^" + re.escape(msg)):
        mp.check_processes(n, p)
    with pytest.raises(ValueError):
        mp.process_chunks(4, n, p)
    with pytest.raises(ValueError):
        mp.row_block(4, n, p)


def test_bad_counts_are_refused():
    mp.check_processes(1, 0)
    mp.check_processes(3, 2)
    with pytest.raises(ValueError, match="n_chunks must be non-negative, got -1"):
        mp.process_chunks(-1, 2, 0)
    with pytest.raises(ValueError, match="rows must be positive, got 0"):
        mp.block_rows(0, 2)
    with pytest.raises(ValueError, match="rows must be positive"):
        mp.row_block(0, 2, 1)
    with pytest.raises(ValueError, match="num_processes must be at least 1"):
        mp.block_rows(4, 0)


@pytest.mark.parametrize("address,expected", [("localhost:1234", ("localhost", 1234)),
                                              ("10.0.0.1:1", ("10.0.0.1", 1)),
                                              ("[::1]:65535", ("::1", 65535)),
                                              ("node-7.cluster:8476", ("node-7.cluster", 8476))])
def test_coordinator_addresses(address, expected):
    assert mp.parse_coordinator(address) == expected


@pytest.mark.parametrize("address,msg", [("localhost", "expected HOST:PORT"),
                                         (":1234", "expected HOST:PORT"),
                                         ("[]:1234", "expected HOST:PORT"),
                                         ("[::1:1234", "expected HOST:PORT"),
                                         ("host]:1234", "expected HOST:PORT"),
                                         ("host:", "the port must be an integer in 1..65535"),
                                         ("host:0", "the port must be an integer in 1..65535"),
                                         ("host:65536", "the port must be"),
                                         ("host:12a", "the port must be"),
                                         ("host:-5", "the port must be")])
def test_bad_coordinator_addresses(address, msg):
    with pytest.raises(ValueError, match=re.escape(f"coordinator '{address}': {msg}")):
        mp.parse_coordinator(address)


# --- the scripts across processes ---------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or tmp_path_factory.mktemp("jax_cache")
    return {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", "PYTHONUNBUFFERED": "1"}


def script(name, out, args, *extra):
    return [sys.executable, str(ROOT / "experiments" / name), "--out", str(out), *args, *extra]


def cluster_flags(port, n, pid, *extra):
    return ["--coordinator", f"localhost:{port}", "--num-processes", str(n), "--process-id",
            str(pid), "--heartbeat-timeout", str(HEARTBEAT_S), *extra]


def start(cmds, env):
    return [subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True) for c in cmds]


def finish(procs, timeout=600):
    """``(return codes, outputs)`` of every process; none may outlive ``timeout``."""
    deadline = time.monotonic() + timeout
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=max(deadline - time.monotonic(), 1))[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise AssertionError(f"a process still ran after {timeout} s") from None
    return [p.returncode for p in procs], outs


def job(name, out, args, n, env, *extra, port=None):
    port = port or free_port()
    return start([script(name, out, args, *cluster_flags(port, n, p, *extra)) for p in range(n)],
                 env)


def assert_ok(rcs, outs):
    assert rcs == [0] * len(rcs), "\n---\n".join(o[-3000:] for o in outs)


def slurm_env(env, n, pid, port):
    """What ``srun`` sets for task ``pid`` of an ``n``-task step on this host (JAX's SLURM
    detection reads these; the coordinator's port comes from JAX_COORDINATOR_PORT)."""
    return {**env, "SLURM_JOB_ID": "4242", "SLURM_STEP_NODELIST": "localhost",
            "SLURM_NTASKS": str(n), "SLURM_PROCID": str(pid), "SLURM_LOCALID": str(pid),
            "JAX_COORDINATOR_PORT": str(port)}


@pytest.fixture(scope="module")
def mc_runs(tmp_path_factory, env):
    """At the same time: one process, two processes started with the flags, and two started as
    the tasks of a (simulated) SLURM step with no flags: ``(one, two, slurm, outputs)``."""
    tmp = tmp_path_factory.mktemp("mp_mc")
    # one process first: the others then load its compiled chunk program from the cache
    rcs, outs = finish(start([script("monte_carlo.py", tmp / "one", MC_ARGS)], env))
    procs = job("monte_carlo.py", tmp / "two", MC_ARGS, 2, env)
    port = free_port()
    procs += [subprocess.Popen(script("monte_carlo.py", tmp / "slurm", MC_ARGS), text=True,
                               env=slurm_env(env, 2, p, port), stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT) for p in range(2)]
    more = finish(procs)
    rcs, outs = rcs + more[0], outs + more[1]
    assert_ok(rcs, outs)
    return tmp / "one", tmp / "two", tmp / "slurm", outs


def assert_same_samples(a: Path, b: Path):
    x, y = read_npz_with_digest(a / "samples.npz"), read_npz_with_digest(b / "samples.npz")
    assert sorted(x) == sorted(y) and "out_fell" in x and len(x["out_fell"]) == 256
    for k in x:
        assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), k
    sx, sy = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sx["controllers"] == sy["controllers"] and sx["config_hash"] == sy["config_hash"]


@pytest.mark.slow
def test_two_processes_give_the_one_process_samples_bit_for_bit(mc_runs):
    one, two, slurm, outs = mc_runs
    assert_same_samples(one, two)
    assert_same_samples(one, slurm)
    assert "SlurmCluster: 2 processes" in outs[3] and "process 1 of 2" in outs[4]
    s1, s2 = (json.loads((d / "summary.json").read_text()) for d in (one, two))
    assert "processes" not in s1 and s2["processes"] == 2 and len(s2["devices"]) == 2
    assert s1["env_steps"] == s2["env_steps"] == 256 * 1000  # both processes' work counted
    assert (s2["chunks"], s2["chunk_size"]) == (CHUNKS, 32)
    assert sorted(p.name for p in (two / "chunks").glob("*")) == [
        f"chunk_{i:06d}.npz" for i in range(CHUNKS)]
    assert json.loads((one / "run.json").read_text()) == json.loads((two / "run.json").read_text())
    assert "process 0 of 2" in outs[1] and "wrote" in outs[1] and "process 0 of" not in outs[0]
    assert "process 1: 4 chunk(s) computed, process 0 wrote" in outs[2]
    assert (two / "DONE").read_text() == "ok\n"


def wait_for(path: Path, procs, timeout=120):
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        assert all(p.poll() is None for p in procs), "a process ended before it was killed"
        time.sleep(0.02)


@pytest.mark.slow
def test_sigkill_of_one_process_then_of_the_whole_job_resumes_bit_identically(
        tmp_path, env, mc_runs):
    out = tmp_path / "killed"
    chunks = out / "chunks"
    # 1. process 1 is killed after its first chunk; process 0 notices within the heartbeat.
    procs = job("monte_carlo.py", out, MC_ARGS, 2, env)
    wait_for(chunks / "chunk_000001.npz", procs)
    procs[1].send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    rcs, outs = finish(procs, timeout=BOUND_S)
    assert rcs[1] == -signal.SIGKILL and rcs[0] != 0, outs[0][-2000:]
    assert time.monotonic() - t0 < BOUND_S
    assert not (out / "summary.json").exists()
    first = sorted(p.name for p in chunks.glob("chunk_*.npz"))
    assert "chunk_000001.npz" in first and len(first) < CHUNKS
    # 2. every process again; the whole job is killed once one more chunk is written.
    procs = job("monte_carlo.py", out, MC_ARGS, 2, env)
    missing = [chunks / f"chunk_{i:06d}.npz" for i in range(CHUNKS)
               if f"chunk_{i:06d}.npz" not in first]
    deadline = time.monotonic() + 120
    while not any(p.exists() for p in missing):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.02)
    for p in procs:
        p.send_signal(signal.SIGKILL)
    finish(procs, timeout=BOUND_S)
    assert not (out / "summary.json").exists()
    # 3. every process again: the finished chunks are skipped, the rest computed.
    rcs, outs = finish(job("monte_carlo.py", out, MC_ARGS, 2, env))
    assert_ok(rcs, outs)
    assert_same_samples(mc_runs[0], out)
    assert sorted(p.name for p in chunks.glob("*")) == [f"chunk_{i:06d}.npz"
                                                        for i in range(CHUNKS)]


@pytest.mark.slow
def test_wrong_or_duplicate_ids_and_an_unreachable_coordinator_fail_clearly(tmp_path, env):
    t0 = time.monotonic()
    port = free_port()
    mc = ["monte_carlo.py"]
    wrong = [start([script(*mc, tmp_path / f"w{i}", MC_ARGS, *flags)], env)[0] for i, flags in
             enumerate((cluster_flags(port, 2, 2), cluster_flags(port, 2, -1),
                        ["--num-processes", "2", "--process-id", "0"],
                        cluster_flags(port, 2, 0, "--init-timeout", "0")))]
    unreachable = start([script(*mc, tmp_path / "u", MC_ARGS,
                                *cluster_flags(free_port(), 2, 1, "--init-timeout", "3"))], env)
    dup_port = free_port()
    duplicate = start([script(*mc, tmp_path / "d", MC_ARGS,
                              *cluster_flags(dup_port, 2, p, "--init-timeout", "5"))
                       for p in (0, 1, 1)], env)
    mismatch_port = free_port()  # process 1 with another seed: both stop, before any chunk
    mismatch = start([script(*mc, tmp_path / "m", MC_ARGS,
                             *cluster_flags(mismatch_port, 2, p), *(["--seed", "12"] * p))
                      for p in (0, 1)], env)
    rcs, outs = finish(wrong, timeout=BOUND_S)
    assert rcs == [2, 2, 2, 2]
    assert "process_id 2 is outside 0..1 (num_processes 2)" in outs[0]
    assert "process_id -1 is outside 0..1" in outs[1]
    assert "--coordinator, --num-processes and --process-id go together" in outs[2]
    assert "--init-timeout and --heartbeat-timeout must be positive" in outs[3]
    assert not any((tmp_path / f"w{i}").exists() for i in range(4))  # refused before any work
    rcs, outs = finish(unreachable, timeout=BOUND_S)
    assert rcs == [1]
    assert "the coordinator localhost:" in outs[0] and "is unreachable after 3 s" in outs[0]
    rcs, outs = finish(duplicate, timeout=BOUND_S)
    assert all(rc != 0 for rc in rcs), rcs
    assert "different incarnation" in "".join(outs)  # JAX's coordinator names the clash
    assert not (tmp_path / "d" / "summary.json").exists()
    rcs, outs = finish(mismatch, timeout=BOUND_S)
    assert rcs == [1, 1], outs
    assert "holds a run with a different configuration" in outs[1]
    assert "process 1 failed: " in outs[0] and "holds a run with a different" in outs[0]
    assert not list((tmp_path / "m" / "chunks").glob("*.npz"))
    assert time.monotonic() - t0 < BOUND_S


class ThreadCluster:
    """Process ``process_id`` of ``n``, played by a thread: ``allgather`` meets the others'."""

    def __init__(self, n, process_id, barrier, slots):
        self.num_processes, self.process_id, self.barrier, self.slots = n, process_id, barrier, slots

    def allgather(self, x):
        self.slots[self.process_id] = np.asarray(x)
        self.barrier.wait()
        out = np.stack(self.slots)
        self.barrier.wait()
        return out


@pytest.mark.parametrize("rows,n", [(4, 2), (5, 2), (3, 4), (4, 1)])
def test_tuning_rows_split_over_processes_gather_the_one_process_rows(rows, n):
    """``tuning_benchmark.Problem.rows``: each process evaluates its block (padded), and the
    gathered blocks are the rows one call over all of them returns, in order, bit for bit."""
    import threading
    from types import SimpleNamespace

    import tuning_benchmark as tb

    rng = np.random.default_rng(rows * 10 + n)
    X = rng.normal(size=(rows, 3)).astype(np.float32)
    idx = np.arange(rows * 2, dtype=np.int32).reshape(rows, 2)
    calls = []

    def fn(X_, idx_, seed):
        calls.append(np.asarray(X_).shape[0])
        return np.asarray(X_).sum(1) * seed + np.asarray(idx_).sum(1), np.asarray(X_) * 2.0

    want = fn(X, idx, 3)
    calls.clear()
    barrier, slots, got = threading.Barrier(n), [None] * n, [None] * n

    def play(p):
        me = SimpleNamespace(cluster=ThreadCluster(n, p, barrier, slots) if n > 1 else
                             tb.mpr.Cluster())
        got[p] = tb.Problem.rows(me, fn, X, idx, 3)

    threads = [threading.Thread(target=play, args=(p,)) for p in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert calls == [mp.block_rows(rows, n)] * n  # every process one call of its block
    for g in got:
        for a, b in zip(g, want, strict=True):
            assert np.asarray(a).shape == b.shape and np.array_equal(np.asarray(a), b)


@pytest.mark.slow
@pytest.mark.skipif(not NIGHTLY, reason="about 70 s of compiles on the 2-core CPU: "
                    "TWIPJAX_PROFILE=nightly runs it")
def test_tuning_benchmark_takes_the_same_iterates_on_two_processes(tmp_path, env):
    """The gradient's example batch and the ES population split over 2 processes: the same
    iterates, held-out losses and env-step counts as one process, bit for bit."""
    # Beside the reference, one process with --rows 2 compiles the programs of each process's
    # block (2 of the 4 rows), so the two processes load them from the cache.
    blocks = ["--rows", "2", "--methods", "pathwise"]
    rcs, outs = finish(start([script("tuning_benchmark.py", tmp_path / "one", TB_ARGS),
                              script("tuning_benchmark.py", tmp_path / "blocks", TB_ARGS, *blocks)],
                             env))
    assert_ok(rcs, outs)
    rcs, outs = finish(job("tuning_benchmark.py", tmp_path / "two", TB_ARGS, 2, env))
    assert_ok(rcs, outs)
    assert "process 1: done" in outs[1]
    names = sorted(p.name for p in (tmp_path / "one" / "runs").glob("*.json"))
    assert names == ["n6_guided_es_s0.json", "n6_pathwise_s0.json", "paper.json"]
    assert names == sorted(p.name for p in (tmp_path / "two" / "runs").glob("*.json"))
    for name in names:
        a, b = (json.loads((tmp_path / d / "runs" / name).read_text()) for d in ("one", "two"))
        if name == "paper.json":
            assert a == b
            continue
        assert a["final_x"] == b["final_x"], name
        assert a["heldout_survival"] == b["heldout_survival"] and a["log"] == b["log"]
        for c, d in zip(a["curve"], b["curve"], strict=True):
            assert (c["iteration"], c["env_steps"], c["heldout_exact_loss"]) == (
                d["iteration"], d["env_steps"], d["heldout_exact_loss"]), name
        assert a["curve"][-1]["iteration"] == 2
