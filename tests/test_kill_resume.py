"""Kill-anywhere resume: SIGKILL ``monte_carlo.py`` and ``tune.py`` at random moments, resume, and
compare with an uninterrupted run bit for bit; damaged chunks and checkpoints are detected.

The kill moments come from ``random.Random(KILL_SEED)`` (printed on failure). The ``ci`` profile
kills each script a few times; ``TWIPJAX_PROFILE=nightly`` kills each 20 times. Every process
shares one JAX persistent compilation cache, so a relaunch costs seconds, not a compile, and
kills land in every phase: start-up, simulation and the atomic writes.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from _common import read_npz_with_digest, write_npz_with_digest  # noqa: E402

NIGHTLY = os.environ.get("TWIPJAX_PROFILE", "ci") == "nightly"
KILLS = 20 if NIGHTLY else 2
KILL_SEED = int(os.environ.get("TWIPJAX_KILL_SEED", "2026"))

# tune.py's quick programs (2 examples) as tests/test_tune.py's run: with the suite's
# compilation cache, whichever test runs second reuses the other's compiles. (The MC chunk
# program matched tests/test_monte_carlo.py's script runs too until those took XLA's default
# emitters, which enter the cache key, for their device-count check.)
MC_ARGS = ["--samples", "100", "--chunk-size", "32", "--duration", "0.5", "--no-figures",
           "--seed", "5"]
TUNE_ARGS = ["--quick", "--method", "pathwise", "--steps", "4", "--batch", "2", "--stop-after", "4",
             "--checkpoint-every", "1"]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """The subprocesses' environment: the suite's compilation cache (``tests/conftest.py``) if it
    has one, else a private one, with every compile cached (no minimum time or size)."""
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or tmp_path_factory.mktemp("jax_cache")
    return {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", "PYTHONUNBUFFERED": "1"}


def _script(name, out, args, extra=()):
    return [sys.executable, str(ROOT / "experiments" / name), "--out", str(out), *args, *extra]


def _run(cmd, env):
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return res


def _kill_and_resume(cmd, env, rng, kills, max_delay, resume_cmd=None):
    """Start ``cmd``; SIGKILL it after a random delay, up to ``kills`` times, relaunching (with
    ``resume_cmd`` once something may be on disk) until a run finishes.

    Returns the delays (s) at which a process was really killed."""
    killed = []
    attempt = 0
    while True:
        proc = subprocess.Popen(resume_cmd if (attempt and resume_cmd) else cmd, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        attempt += 1
        if len(killed) < kills:
            delay = rng.uniform(0.2, max_delay)
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
                proc.communicate()
                killed.append(round(delay, 2))
                continue
        out, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, out[-3000:]
        return killed, out


def _mc_result(out: Path):
    summary = json.loads((out / "summary.json").read_text())
    samples = read_npz_with_digest(out / "samples.npz")
    return summary, samples


@pytest.fixture(scope="module")
def mc_runs(tmp_path_factory, env):
    """Two uninterrupted ``monte_carlo.py`` runs of MC_ARGS: ``(reference, warm, cold_s,
    warm_s)``. The first also fills the compilation cache; the second, warm, times a relaunch
    (the kill test's delays) and is the damaged-chunks test's starting run."""
    tmp = tmp_path_factory.mktemp("mc_runs")
    t0 = time.time()
    _run(_script("monte_carlo.py", tmp / "straight", MC_ARGS), env)
    started = time.time()
    _run(_script("monte_carlo.py", tmp / "warm", MC_ARGS), env)
    return tmp / "straight", tmp / "warm", started - t0, time.time() - started


@pytest.mark.slow
def test_monte_carlo_killed_anywhere_resumes_bit_identically(tmp_path, env, mc_runs):
    ref, _, cold, warm = mc_runs
    rng = random.Random(KILL_SEED)
    out = tmp_path / "killed"
    killed, _ = _kill_and_resume(_script("monte_carlo.py", out, MC_ARGS), env, rng, KILLS,
                                 max_delay=1.1 * warm)
    assert killed, f"no run was killed (warm run {warm:.1f} s, reference {cold:.1f} s)"
    (s_ref, a_ref), (s_out, a_out) = _mc_result(ref), _mc_result(out)
    assert sorted(a_ref) == sorted(a_out)
    for k in a_ref:
        assert np.array_equal(a_ref[k], a_out[k]), (k, killed, KILL_SEED)
    assert s_ref["controllers"] == s_out["controllers"]
    assert (s_ref["samples"], s_ref["chunks"]) == (s_out["samples"], s_out["chunks"]) == (100, 4)
    # No chunk lost or doubled, and no temporary file was taken for a chunk.
    assert sorted(p.name for p in (out / "chunks").glob("chunk_*.npz")) == [
        f"chunk_{i:06d}.npz" for i in range(4)]


@pytest.mark.slow
def test_damaged_chunks_are_recomputed_and_a_damaged_manifest_is_refused(tmp_path, env, mc_runs):
    out = tmp_path / "run"
    shutil.copytree(mc_runs[1], out)  # a finished run of MC_ARGS (the fixture's warm one)
    cmd = _script("monte_carlo.py", out, MC_ARGS)
    reference = _mc_result(mc_runs[0])[1]  # the other uninterrupted run: the same bits
    chunks = out / "chunks"
    # 1. truncated (a half-written file copied over by hand, or a full disk)
    data = (chunks / "chunk_000001.npz").read_bytes()
    (chunks / "chunk_000001.npz").write_bytes(data[: len(data) // 2])
    # 2. contents changed with the old checksum kept: a silent bit flip in a stored outcome
    arrays = read_npz_with_digest(chunks / "chunk_000002.npz")
    digest = np.load(chunks / "chunk_000002.npz")["sha256"]
    arrays["out_fell"] = ~arrays["out_fell"]
    np.savez(chunks / "chunk_000002.npz", sha256=digest, **arrays)
    # 3. a chunk of an older twipjax, with no checksum at all
    arrays = read_npz_with_digest(chunks / "chunk_000003.npz")
    np.savez(chunks / "chunk_000003.npz", **arrays)
    (out / "DONE").unlink()
    res = _run(cmd, env)
    assert "chunk_000001.npz: unreadable or truncated" in res.stdout
    assert "chunk_000002.npz: checksum mismatch" in res.stdout
    assert "chunk_000003.npz: no checksum" in res.stdout
    assert res.stdout.count("recomputing chunk") == 3
    again = _mc_result(out)[1]
    for k in reference:
        assert np.array_equal(reference[k], again[k]), k
    manifest = json.loads((out / "run.json").read_text())
    manifest["config"]["seed"] = 6  # an edited manifest would silently mix two runs
    (out / "run.json").write_text(json.dumps(manifest))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert res.returncode != 0 and "run.json: checksum mismatch" in res.stderr


def test_chunk_digest_covers_names_dtypes_shapes_and_bytes(tmp_path):
    a = {"x": np.arange(6, dtype=np.int32), "y": np.ones(3)}
    write_npz_with_digest(tmp_path / "a.npz", a)
    back = read_npz_with_digest(tmp_path / "a.npz")
    assert set(back) == {"x", "y"} and np.array_equal(back["x"], a["x"])
    from _common import array_digest

    base = array_digest(a)
    assert array_digest({"x": a["x"].reshape(2, 3), "y": a["y"]}) != base  # shape
    assert array_digest({"x": a["x"].astype(np.int64), "y": a["y"]}) != base  # dtype
    assert array_digest({"z": a["x"], "y": a["y"]}) != base  # name
    assert array_digest({"x": a["x"], "y": a["y"] * (1 + 2**-52)}) != base  # one ulp
    assert array_digest(dict(reversed(list(a.items())))) == base  # order-free


def _large_cache_entries(env, min_bytes=100_000):
    """Names of the compilation cache's entries of at least ``min_bytes`` (compiled programs of
    the size of a tuning gradient; eager ops and small helpers are a few kB)."""
    cache = Path(env["JAX_COMPILATION_CACHE_DIR"])
    return {p.name for p in cache.glob("*") if p.is_file() and p.stat().st_size >= min_bytes}


@pytest.mark.slow
def test_tune_killed_anywhere_resumes_bit_identically(tmp_path, env):
    ref = tmp_path / "straight"
    before = _large_cache_entries(env)
    t0 = time.time()
    _run(_script("tune.py", ref, TUNE_ARGS), env)
    cold = time.time() - t0
    rng = random.Random(KILL_SEED + 1)
    out = tmp_path / "killed"
    if _large_cache_entries(env) - before:
        # the reference run compiled its programs: a second run times a warm relaunch
        started = time.time()
        _run(_script("tune.py", tmp_path / "timing", TUNE_ARGS), env)
        warm = time.time() - started
    else:
        # it found them all in the cache (tests/test_tune.py's quick run compiles the same
        # ones), so it was itself a warm relaunch
        warm = cold
    killed, _ = _kill_and_resume(_script("tune.py", out, TUNE_ARGS), env, rng, KILLS,
                                 max_delay=1.1 * warm,
                                 resume_cmd=_script("tune.py", out, TUNE_ARGS, ["--resume"]))
    assert killed, f"no run was killed (warm {warm:.1f} s, cold {cold:.1f} s)"
    a = json.loads((ref / "checkpoint.json").read_text())
    b = json.loads((out / "checkpoint.json").read_text())
    assert a["step"] == b["step"] == 4
    assert a == b, (killed, KILL_SEED)  # params, optimiser state, history and checksum

    # A damaged checkpoint is refused with a message, never resumed from.
    edited = dict(b, params=[p * 1.01 for p in b["params"]])
    (out / "checkpoint.json").write_text(json.dumps(edited))
    res = subprocess.run(_script("tune.py", out, TUNE_ARGS, ["--resume"]), capture_output=True,
                         text=True, env=env)
    assert res.returncode != 0 and "checkpoint.json: checksum mismatch" in res.stderr
    (out / "checkpoint.json").write_text(json.dumps(b)[:200])
    res = subprocess.run(_script("tune.py", out, TUNE_ARGS, ["--resume"]), capture_output=True,
                         text=True, env=env)
    assert res.returncode != 0 and "malformed JSON" in res.stderr
