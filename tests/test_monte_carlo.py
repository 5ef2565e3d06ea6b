import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import make_surface
from twipjax.optimize import monte_carlo as mc
from twipjax.scenarios import stack

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from _common import f32  # noqa: E402
from conftest import SUITE_XLA_FLAGS  # noqa: E402

P = paper_robot()
ROOT = Path(__file__).resolve().parents[1]
NAMES = ["pid", "mtte", "proposed"]
CTRLS = stack([paper_controller(m) for m in NAMES])
PAPER_ICE = {"ice_mu_s": (0.2, 0.2), "ice_mu_k_ratio": (0.5, 0.5), "patch_start": (0.5, 1.5),
             "patch_length": (3.0, 5.0)}


def outcomes_of(summary):
    return {k: np.asarray(getattr(summary, k)) for k in summary._fields}


@pytest.mark.parametrize("overrides,match", [
    ({"ice_mu_s": (-0.1, 0.2)}, "μ must be >= 0"),
    ({"ice_mu_k_ratio": (0.5, 1.2)}, "μ_k > μ_s"),
    ({"ice_mu": (0.1, 0.2)}, "unknown field"),
    ({"patch_start": (3.0, 1.0)}, "low <= high"),
    ({"patch_length": "long"}, "expected"),
    ({"one_wheel_prob": 1.5}, "probability"),
])
def test_bad_distributions(overrides, match):
    with pytest.raises(ValueError, match=match):
        mc.distributions_from_dict(overrides)


def test_same_seed_same_samples_whatever_the_chunk_size():
    dist = mc.distributions_from_dict({})
    run = jax.jit(lambda idx: mc.run_chunk(idx, 7, dist, P, CTRLS, duration=1.0))
    p_all, o_all = run(jnp.arange(48))
    parts = [run(jnp.arange(a, a + 16)) for a in (0, 16, 32)]  # one more compiled shape, not two
    for field in o_all._fields:
        joined = np.concatenate([np.asarray(getattr(o, field)) for _, o in parts])
        np.testing.assert_array_equal(joined, np.asarray(getattr(o_all, field)), err_msg=field)
    joined = np.concatenate([np.asarray(p.ice_mu_k) for p, _ in parts])
    np.testing.assert_array_equal(joined, np.asarray(p_all.ice_mu_k))
    assert np.all(np.asarray(p_all.ice_mu_k) <= np.asarray(p_all.ice_mu_s))
    assert np.unique(np.asarray(p_all.patch_start)).size == 48  # really different samples


def test_nan_sample_counts_as_diverged_not_poison():
    ctrl = paper_controller("pid")
    broken = ctrl._replace(gains=jnp.array([jnp.nan, -15.0, -15.0, -1.2]))  # bypasses validation
    init = lon.rolling_state(P)
    ref = lambda t: Reference(jnp.ones_like(t), jnp.zeros_like(t))  # noqa: E731
    f = jax.jit(lambda c: sim.simulate_summary("longitudinal", init, ref, 500, P, make_surface(), c))
    bad, good = f(broken), f(ctrl)
    assert bool(bad.diverged) and not bool(bad.fell) and not bool(good.diverged)
    assert all(bool(jnp.isfinite(x)) for x in (bad.max_abs_pitch, bad.final_x))  # frozen state
    outcomes = {k: np.array([[np.asarray(getattr(good, k))], [np.asarray(getattr(bad, k))]])
                for k in good._fields}
    outcomes["max_slip"][1, 0] = np.nan
    stats = mc.summarize(outcomes, ["pid"])["pid"]
    assert stats["diverged"] == 1 and stats["survived"] == 1 and stats["survival_rate"] == 0.5
    assert all(v is not None and np.isfinite(v) for v in stats["max_slip_mps"].values())


def test_wilson_interval():
    lo, hi = mc.wilson_interval(50, 100)
    assert lo == pytest.approx(0.4038, abs=1e-4) and hi == pytest.approx(0.5962, abs=1e-4)
    assert mc.wilson_interval(0, 10)[0] == pytest.approx(0.0, abs=1e-12)
    assert mc.wilson_interval(10, 10)[1] == pytest.approx(1.0, abs=1e-12)


def _run_float32(n, seed, dist, scenario="random"):
    """``mc.run_chunk`` over samples ``0..n-1`` in float32, the precision ``monte_carlo.py`` runs
    in unless given ``--x64`` (the README's survival figures come from such runs): x64 off while
    tracing and running, the controllers cast by the scripts' ``f32`` (from host arrays, so the
    integer leaves become int32 as they are in a script). Returns numpy trees."""
    with jax.enable_x64(False):
        ctrls = f32(jax.tree.map(np.asarray, CTRLS))
        run = jax.jit(lambda idx: mc.run_chunk(idx, seed, dist, P, ctrls, scenario=scenario))
        return jax.tree.map(np.asarray, run(jnp.arange(n)))


@pytest.mark.slow
def test_survival_is_monotone_in_friction():
    # 1000 samples, 333 per third of μ_k (measured survival, lowest third to highest: pid 0.57,
    # 0.87, 0.97; mtte 0.63, 0.90, 0.99; proposed 0.90, 0.98, 1.00): enough to show each
    # controller's rise beyond its Wilson 95 % intervals, which 2000 samples only made narrower
    dist = mc.distributions_from_dict({"ice_mu_s": (0.03, 0.4)})
    p, o = _run_float32(1000, 1, dist)
    assert p.ice_mu_k.dtype == np.float32 and o.max_abs_pitch.dtype == np.float32
    mu_k = np.asarray(p.ice_mu_k)
    survived = ~(np.asarray(o.fell) | np.asarray(o.diverged))
    edges = np.append(np.quantile(mu_k, [0, 1 / 3, 2 / 3]), mu_k.max() + 1e-9)
    for c, name in enumerate(NAMES):
        rates = []
        for a, b in zip(edges[:-1], edges[1:]):
            m = (mu_k >= a) & (mu_k < b)
            k, n = int(survived[m, c].sum()), int(m.sum())
            rates.append((k / n, mc.wilson_interval(k, n)))
        for (_, w0), (_, w1) in zip(rates, rates[1:]):
            assert w1[1] >= w0[0], (name, rates)  # more friction never hurts beyond sampling error
        assert rates[-1][0] >= rates[0][0], (name, rates)
        # ... and from the lowest third to the middle one it helps beyond sampling error
        assert rates[0][1][1] < rates[1][1][0], (name, rates)
    assert survived[mu_k < edges[1], 0].mean() < 0.75  # the low-friction third is hard for pid (0.57)


@pytest.mark.slow
@pytest.mark.parametrize("scenario,length", [("acceleration", (3.0, 5.0)),
                                              ("deceleration", (4.0, 6.0))])
def test_proposed_beats_pid_and_mtte_on_the_papers_ice(scenario, length):
    dist = mc.distributions_from_dict({**PAPER_ICE, "patch_length": length})
    # the gaps dwarf the intervals at n = 256 (measured, pid / mtte / proposed: acceleration
    # 0.004 / 0.27 [0.22, 0.33] / 0.87 [0.82, 0.91], deceleration 0.000 / 0.27 / 0.89 [0.85,
    # 0.92]); 512 samples gave the same rates within 0.02 at twice the run time
    _, o = _run_float32(256, 2, dist, scenario)
    stats = mc.summarize(outcomes_of(o), NAMES)
    prop = stats["proposed"]["survival_wilson95"]
    for other in ("pid", "mtte"):
        assert stats[other]["survival_wilson95"][1] < prop[0], stats  # non-overlapping


def _script(out, *extra, devices=1, env_extra=None):
    """monte_carlo.py with XLA's default options, as users run it (the suite's compile flags,
    conftest.SUITE_XLA_FLAGS, removed): the per-sample bits are the same for any device count
    with those; with the suite's faster-compiling elemental emitters a sharded run differs in
    float32's last bit (measured 3.7e-8 in max |pitch| with 2 and 4 devices), while any chunk
    size on one device still agrees."""
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    for flag in SUITE_XLA_FLAGS:
        flags = flags.replace(flag, "")
    env["XLA_FLAGS"] = " ".join(flags.split())
    if devices != 1:
        env["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={devices}"
    env.update(env_extra or {})
    cmd = [sys.executable, str(ROOT / "experiments" / "monte_carlo.py"), "--samples", "40",
           "--duration", "0.5", "--seed", "5", "--out", str(out), "--no-figures", *extra]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)


def _samples(out):
    with np.load(out / "samples.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.slow
def test_script_devices_chunks_and_resume(tmp_path):
    a = tmp_path / "one_device"
    _script(a, "--chunk-size", "40")
    b = tmp_path / "four_devices"
    _script(b, "--chunk-size", "12", devices=4)
    c = tmp_path / "resumed"
    first = _script(c, "--chunk-size", "16", "--max-chunks", "1")
    assert "run again to resume" in first.stdout and not (c / "summary.json").exists()
    _script(c, "--chunk-size", "16")
    ref = _samples(a)
    for other in (b, c):
        got = _samples(other)
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{other.name}: {k}")
    summary = json.loads((b / "summary.json").read_text())
    assert summary["schema"] == "twipjax.monte_carlo" and len(summary["devices"]) == 4
    assert set(summary["controllers"]) == set(NAMES)
    with pytest.raises(subprocess.CalledProcessError):  # same --out, different configuration
        _script(c, "--chunk-size", "16", "--seed", "6")
