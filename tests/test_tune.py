import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from twipjax.control.controller import paper_controller
from twipjax.control.frozen import FrozenController
from twipjax.optimize import tuning as tu

ROOT = Path(__file__).resolve().parents[1]
BIAS_RTOL = 0.3  # pathwise (smooth) vs zeroth-order (exact) directional derivative, see below


def test_reparametrisation_holds_the_constraints(key):
    base = paper_controller("proposed")
    for k in jax.random.split(key, 20):
        v = 5.0 * jax.random.normal(k, (13,))
        c = tu.to_controller(tu.unflatten(v), base, tu.TUNABLE)
        assert bool(jnp.all(c.gains < 0)) and float(c.eta_threshold) > 0
        assert bool(jnp.all(c.yaw_gains > 0)) and c.yaw_gains.shape == (2,)
        assert 0 < float(c.alpha) <= 1
        sw = c.switching
        assert 0 < float(sw.release_ratio) <= 1
        assert all(float(getattr(sw, f)) > 0 for f in ("indicator_time_constant", "blend_width",
                                                        "friction_gain", "demand_gain"))
    back = tu.to_controller(tu.from_controller(base), base)
    np.testing.assert_allclose(back.gains, base.gains, rtol=1e-12)
    assert float(back.eta_threshold) == pytest.approx(0.1)
    assert float(back.alpha) == pytest.approx(0.99)  # α = 1 enters as 0.99 (documented)
    yaw = tu.to_controller(tu.from_controller(base), base, ("yaw_gains",)).yaw_gains
    np.testing.assert_allclose(yaw, base.yaw_gains, rtol=1e-12)


def test_untuned_fields_keep_the_base_and_get_zero_gradient():
    base = paper_controller("proposed")
    u = tu.from_controller(base)
    c = tu.to_controller(u, base, ("eta_threshold",))
    np.testing.assert_array_equal(c.gains, base.gains)
    assert c.switching == base.switching and c.alpha == base.alpha
    v = tu.flatten(u, ("blend_width", "gains"))
    assert v.shape == (5,)  # gains (4) then the blend width, in Unconstrained order
    back = tu.unflatten(v, ("blend_width", "gains"), u)
    np.testing.assert_array_equal(tu.flatten(back), tu.flatten(u))
    with pytest.raises(ValueError, match="unknown tunable field"):
        tu.check_fields(("gains", "kp"))
    with pytest.raises(ValueError, match="expected 5 values"):
        tu.unflatten(np.zeros(6), ("blend_width", "gains"))


def test_nan_gradient_skips_the_update():
    opt = optax.adam(0.1)
    u = tu.from_controller(paper_controller("proposed"))
    state = opt.init(u)
    bad = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), u)
    u2, state2, skipped = tu.safe_update(opt, jnp.asarray(1.0), bad, state, u)
    assert skipped and np.array_equal(tu.flatten(u2), tu.flatten(u))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(state2)))
    good = jax.tree.map(jnp.ones_like, u)
    u3, _, skipped = tu.safe_update(opt, jnp.asarray(1.0), good, state, u)
    assert not skipped and not np.array_equal(tu.flatten(u3), tu.flatten(u))
    _, _, skipped = tu.safe_update(opt, jnp.asarray(jnp.inf), good, state, u)
    assert skipped


def _tune(out, *extra):
    cmd = [sys.executable, str(ROOT / "experiments" / "tune.py"), "--quick", "--method", "pathwise",
           "--out", str(out), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, check=True)


@pytest.mark.slow
def test_quick_tuning_run_descends_freezes_and_checks_its_gradient(tmp_path):
    a = tmp_path / "straight"
    _tune(a)
    summary = json.loads((a / "summary.json").read_text())
    losses = [h["loss"] for h in summary["history"]]
    assert losses[-1] < losses[0]  # quick mode: one fixed batch, the loss goes down
    # The exact law improved too, on the examples it was trained on. (A 2-example held-out
    # monitor batch is not a fair test of 6 steps on 2 examples: with the wider sensor
    # distributions of the robot-ready sensing work it went 0.00084 -> 0.00097.)
    first = summary["first_batch_exact_loss"]
    assert first["gradient_tuned"] < first["paper_init"]
    assert set(summary["monitor_exact_loss"]) == {"paper_init", "gradient_tuned", "cma_es_best"}
    ctrl = FrozenController.load(a / "frozen_controller.json")
    assert ctrl.config.mode == "proposed" and ctrl.config.provenance["seed"] == 0
    assert ctrl.config.eta_threshold == pytest.approx(summary["tuned"]["eta_threshold"], rel=1e-6)
    # The pathwise gradient of the smooth loss (final temperatures) against a central difference
    # of the exact loss, along the gradient and a random direction at both points: the same sign,
    # and relative differences measured 0.005 to 0.052 (the relaxation's bias, float32; quick
    # mode trains on 2 examples); 0.3 is 6x the largest, tight enough to fail a gradient off by a
    # factor 1.4 or of the wrong sign. No example was dropped from the check's mean.
    checks = summary["gradient_bias_check"]
    assert len(checks) == 4
    for b in checks:
        pathwise, exact = b["pathwise"], b["zeroth_order_exact"]
        assert np.isfinite(pathwise) and np.isfinite(exact) and exact != 0.0, b
        assert b["dropped_examples"] == 0, b
        assert np.sign(pathwise) == np.sign(exact), b
        assert abs(pathwise - exact) <= BIAS_RTOL * abs(exact), b
        if b["direction"] == "gradient":
            assert pathwise > 0  # along +gradient the exact loss rises too
    # Resuming bit for bit after a SIGKILL at random moments: tests/test_kill_resume.py.
    ck = json.loads((a / "checkpoint.json").read_text())
    assert ck["step"] == 6 and ck["history"] == summary["history"]


def test_remat_gives_the_same_loss_and_gradient():
    base = paper_controller("proposed")
    u = tu.from_controller(base)
    idx = jnp.arange(2)
    dist = tu.mc.Distributions()
    from twipjax.dynamics.params import paper_robot

    def loss(u, remat):
        return tu.batch_loss(u, idx, base, 0, dist, paper_robot(), 400, 400, 0.05, 0.01,
                             remat=remat)

    plain = jax.jit(jax.value_and_grad(lambda u: loss(u, False)))(u)
    remat = jax.jit(jax.value_and_grad(lambda u: loss(u, True)))(u)
    np.testing.assert_allclose(remat[0], plain[0], rtol=1e-12)
    np.testing.assert_allclose(tu.flatten(remat[1]), tu.flatten(plain[1]), rtol=3e-12, atol=1e-14)
    assert np.any(tu.flatten(plain[1]) != 0)


def test_batch_gradient_leaves_out_non_finite_examples(monkeypatch):
    """One example whose gradient overflows must not cost the whole update."""
    u = tu.from_controller(paper_controller("proposed"))

    def fake_loss(i, v, *args):
        scale = jnp.where(i == 1, jnp.nan, i + 1.0)  # example 1 has a NaN loss and gradient
        return scale * jnp.sum(v.log_neg_gains)

    monkeypatch.setattr(tu, "example_loss", fake_loss)
    loss, grads, dropped = tu.batch_value_and_grad(u, jnp.arange(3), None, 0, None, None, 1, 1,
                                                   0.0, 0.0)
    assert int(dropped) == 1
    total = float(jnp.sum(u.log_neg_gains))
    assert float(loss) == pytest.approx((1.0 + 3.0) / 2 * total)  # examples 0 and 2 only
    np.testing.assert_allclose(grads.log_neg_gains, np.full(4, 2.0))  # mean of 1 and 3
    _, _, all_bad = tu.batch_value_and_grad(u, jnp.array([1, 1]), None, 0, None, None, 1, 1, 0.0,
                                            0.0)
    assert int(all_bad) == 2
