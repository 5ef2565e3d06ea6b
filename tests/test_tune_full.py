"""Tuning on the full plant: the yaw gains get a gradient, more yaw gain tracks the turn, and
``tune.py --plant full`` tunes and freezes them."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control.controller import paper_controller
from twipjax.control.frozen import FrozenController
from twipjax.dynamics.params import paper_robot
from twipjax.optimize import monte_carlo as mc
from twipjax.optimize import tuning as tu

STEPS = 200
# one-wheel ice under every example, a turn from t = 0.05 s, noiseless sensors
DIST = mc.Distributions(one_wheel_prob=1.0, t_step=(0.05, 0.05), patch_start=(0.0, 0.0),
                        ice_mu_s=(0.1, 0.1), initial_pitch_deg=(0.0, 0.5), noise_scale=(0, 0),
                        bias_scale=(0, 0), encoder_cpr=(0, 0), sensor_delay=(0, 0))
YAW_REF = (0.5, 1.0)
ROOT = Path(__file__).resolve().parents[1]


def test_yaw_gain_gradient_on_the_full_plant():
    base = paper_controller("proposed")
    u = tu.from_controller(base)
    idx = jnp.arange(1)

    def loss(u, plant):
        # limiter temperature 0.05; the exact contact law (a static 0.0 skips the Newton steps)
        return tu.batch_loss(u, idx, base, 0, DIST, paper_robot(), STEPS, STEPS, 0.05, 0.0,
                             fields=tu.FULL_FIELDS, plant=plant, yaw_rate_ref=YAW_REF)

    value_and_grad = jax.jit(jax.value_and_grad(lambda u: loss(u, "full")))
    value, grad = value_and_grad(u)
    g = np.asarray(grad.log_yaw_gains)
    assert np.all(np.isfinite(g)) and np.all(g != 0)
    # The turn is tracked better with more yaw gain: the loss falls as both yaw gains are scaled
    # up from 3 % to 100 % of the paper's (measured 0.690, 0.661, 0.589, 0.441). This is asserted
    # on values, not on the gradient's sign: at this point the pathwise gradient of the exact-
    # contact loss disagrees with central differences (K_Pψ: +1.28 against -1.85 at h = 1e-4;
    # with smooth contact, 0.02, it explodes to 5.6e6), the rugged landscape issue 17 measures;
    # its sign flipped when the inertias became computed (d772f7c).
    values = [float(value_and_grad(u._replace(
        log_yaw_gains=jnp.asarray(u.log_yaw_gains) + np.log(scale)))[0])
        for scale in (0.03, 0.1, 0.3)] + [float(value)]
    assert all(a > b for a, b in zip(values, values[1:])), values
    # the longitudinal plant has no yaw: the same field gets exactly zero derivative (forward
    # mode along the two yaw gains: the same two numbers as the gradient's yaw entries, for half
    # the compile time of a reverse pass)
    lon = jax.jit(jax.jacfwd(lambda y: loss(u._replace(log_yaw_gains=y), "longitudinal")))(
        jnp.asarray(u.log_yaw_gains))
    assert lon.shape == (2,)
    np.testing.assert_array_equal(np.asarray(lon), 0.0)
    assert float(value) > 0


@pytest.mark.slow
def test_tune_script_on_the_full_plant_tunes_and_freezes_the_yaw_gains(tmp_path):
    """``tune.py --plant full`` end to end: one-wheel ice and yaw-rate references in training,
    the yaw gains tuned with the rest and frozen, held out on one-wheel surfaces only, and the
    tuned law also scored with the paper's yaw gains."""
    out = tmp_path / "full"
    subprocess.run([sys.executable, str(ROOT / "experiments" / "tune.py"), "--quick", "--plant",
                    "full", "--method", "pathwise", "--steps", "2", "--out", str(out)], check=True,
                   capture_output=True, text=True)
    s = json.loads((out / "summary.json").read_text())
    cfg = s["config"]
    assert cfg["plant"] == "full" and cfg["fields"] == list(tu.FULL_FIELDS)
    assert cfg["distributions"]["one_wheel_prob"] == mc.FULL_PLANT_ONE_WHEEL_PROB
    assert cfg["yaw_rate_ref"] == [-1.0, 1.0]
    paper_yaw = np.asarray(paper_controller("proposed").yaw_gains)
    np.testing.assert_allclose(s["paper"]["yaw_gains"], paper_yaw, rtol=1e-6)
    # Adam (lr 0.05, log-parametrised gains) moves each yaw gain by about 5 % a step
    tuned_yaw = np.asarray(s["tuned"]["yaw_gains"])
    assert np.all(np.abs(np.log(tuned_yaw / paper_yaw)) > 0.02), tuned_yaw
    assert s["history"][-1]["yaw_gains"] == pytest.approx(list(tuned_yaw), rel=1e-6)
    losses = [h["loss"] for h in s["history"]]
    assert losses[-1] < losses[0]  # one fixed batch in quick mode: the smooth loss goes down
    first = s["first_batch_exact_loss"]
    assert first["gradient_tuned"] < first["paper_init"]  # and the exact law improved on it
    held = s["held_out_distribution"]
    assert held == {"plant": "full", "one_wheel_prob": 1.0, "seed": 1000, "samples": 64}
    assert set(s["held_out"]) == {"paper", "tuned", "tuned_paper_yaw_gains"}
    for name, stats in s["held_out"].items():
        lo, hi = stats["survival_wilson95"]
        assert lo <= stats["survival_rate"] <= hi, name
    # The frozen file is the tuned law, yaw gains included, and loads as the runtime controller
    ctrl = FrozenController.load(out / "frozen_controller.json")
    assert ctrl.config.yaw_gains == pytest.approx(tuple(tuned_yaw), rel=1e-6)
    assert ctrl.config.gains == pytest.approx(tuple(s["tuned"]["gains"]), rel=1e-6)
    assert (out / "scenarios_paper_vs_tuned.png").stat().st_size > 10_000
