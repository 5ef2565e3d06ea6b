"""The residual MLP's default feature normalisation and its Glorot-uniform initialisation.

:mod:`twipjax.control.residual` normalises each feature s_j as ``f_j = (s_j − centre_j) ⊙
scale_j`` with ``FEATURE_SCALE`` = 1 / typical magnitude, and draws ``W₁`` Glorot-uniform
(U(±√(6 / (F + H))), variance 2 / (F + H), which keeps a tanh layer's activations of order one).
These tests pin the typical magnitudes (their physical reading below), the features of one
hand-made period through ``residual_step``, and the initial weights' bound and variance.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control.controller import Reference
from twipjax.control.residual import (
    FEATURE_SCALE,
    FEATURES,
    init_mlp,
    residual_init,
    residual_params,
    residual_step,
)
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import Measurement

P = paper_robot()
DT = 1e-3
TYPICAL = {
    # feature: (typical magnitude, unit) — what "1" of a normalised feature means
    "pitch": (0.1, "rad"),  # ≈ 6°, where the paper's PD (K_Pθ = −120) asks 12 N·m
    "pitch_rate": (1.0, "rad/s"),
    "velocity_error": (1.0, "m/s"),  # the paper's reference steps are 1 m/s (§4)
    "velocity_integral": (1.0, "m"),
    "indicator": (1.0, "1"),  # η is already normalised by r ω̇_max (eq. 6): 1 = slip at ω̇_max
    "limiter": (1.0, "1"),  # the gate lies in [0, 1]: 1 = limit fully engaged
    "tau_max": (10.0, "N·m"),  # one scale for both torques, which the limiter compares
    "tau": (10.0, "N·m"),
}
FEATURE_TOL = 1e-12  # normalised features against raw / typical (float64, a few operations)
RECIPROCAL_RTOL = 1e-15  # 1 / m against the stored constants (exact for these m)
INDICATOR_RTOL = 1e-12  # η of the hand-made IMU reading: eq. (7) inverted and back
# Glorot draws: N = H·F uniform weights; their std within 5 standard errors (≈ 0.34 % each here)
HIDDEN = 4096
STD_RTOL = 5.0 * math.sqrt(0.8 / (4 * HIDDEN * len(FEATURES)))
EXTREME_FRACTION = 0.002  # the largest |w| of N draws lies within 0.2 % of the bound


def test_feature_scale_is_one_over_the_documented_typical_magnitudes():
    """``FEATURE_SCALE`` is 1 / typical magnitude, feature by feature (TYPICAL above); the two
    dimensionless features are left as they are and the two torques share one scale."""
    assert tuple(TYPICAL) == tuple(FEATURES)
    np.testing.assert_allclose(FEATURE_SCALE, [1.0 / m for m, _ in TYPICAL.values()], rtol=RECIPROCAL_RTOL)
    scale = dict(zip(FEATURES, FEATURE_SCALE))
    assert scale["indicator"] == scale["limiter"] == 1.0
    assert scale["tau_max"] == scale["tau"]
    np.testing.assert_array_equal(residual_params().feature_scale, FEATURE_SCALE)


def test_features_of_one_period_are_the_signals_over_their_typical_magnitudes():
    """One period of the default residual law from a robot leaning θ = 0.02 rad, pitching at
    0.3 rad/s, wheels still, V_ref = 0.5 m/s, and the IMU reading a chassis acceleration of
    η = 0.3 (> η* = 0.1: the limit engages, gate 1), 1 N·m measured per wheel: each normalised
    feature is its signal (by hand: θ, θ̇, V_ref − 0, dt V_ref, η, 1; τ̂_max and τ from the law)
    divided by its typical magnitude, and the torque features keep the ratio τ / τ̂_max."""
    params = residual_params()
    pitch, rate, v_ref, eta = 0.02, 0.3, 0.5, 0.3
    # a_x cosθ + a_z sinθ − l_imu (θ̈ cosθ − θ̇² sinθ) = V̇ (eq. 7 inverted) with θ̈ = 0 here
    v_dot = eta * P.r * P.wheel_acc_max
    s, c = math.sin(pitch), math.cos(pitch)
    a_z = -P.g * c - P.l_imu * rate**2
    a_x = (v_dot - a_z * s - P.l_imu * rate**2 * s) / c
    meas = Measurement(imu_acc=jnp.array([a_x, a_z]), pitch=jnp.asarray(pitch),
                       pitch_rate=jnp.asarray(rate), yaw_rate=jnp.asarray(0.0),
                       encoder=jnp.zeros(2), motor_torque=jnp.array([1.0, 1.0]))
    state = residual_init(meas, params)
    _, _, info = jax.jit(residual_step)(state, meas, Reference(jnp.asarray(v_ref), jnp.asarray(0.0)),
                                        params, 0.0)
    paper = info.paper
    assert float(paper.indicator) == pytest.approx(eta, rel=INDICATOR_RTOL)
    assert float(paper.limiter) == 1.0
    raw = [pitch, rate, v_ref, DT * v_ref, eta, 1.0, float(paper.tau_max), float(paper.tau)]
    expected = [x / m for x, (m, _) in zip(raw, TYPICAL.values())]
    np.testing.assert_allclose(info.features, expected, rtol=FEATURE_TOL, atol=FEATURE_TOL)
    assert float(info.features[7] / info.features[6]) == pytest.approx(
        float(paper.tau / paper.tau_max), rel=FEATURE_TOL)
    assert float(info.residual) == 0.0  # the output layer starts at zero


def test_init_is_glorot_uniform(key):
    """W₁ ~ U(±√(6 / (F + H))): every weight within the bound, the extremes reach it, and the
    variance is Glorot's 2 / (F + H); b₁, W₂ and b₂ start at zero."""
    f = len(FEATURES)
    mlp = init_mlp(key, f, HIDDEN)
    w = np.asarray(mlp.w1)
    assert w.shape == (HIDDEN, f)
    bound = math.sqrt(6.0 / (f + HIDDEN))
    assert np.max(np.abs(w)) <= bound
    assert np.max(w) > bound * (1 - EXTREME_FRACTION) and np.min(w) < -bound * (1 - EXTREME_FRACTION)
    assert abs(w.std() / math.sqrt(2.0 / (f + HIDDEN)) - 1.0) < STD_RTOL
    assert not np.any(mlp.b1) and not np.any(mlp.w2) and float(mlp.b2) == 0.0
    # the default width too: H = 32, bound √(6 / 40)
    small = np.asarray(init_mlp(key).w1)
    assert small.shape == (32, f) and np.max(np.abs(small)) <= math.sqrt(6.0 / (f + 32))
