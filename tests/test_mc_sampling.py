"""The Monte-Carlo example's robot and sensors: ``perturbed_robot`` and ``sample_sensors``."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import realistic_sensors
from twipjax.optimize import monte_carlo as mc

P = paper_robot()
N = 2000
SCALED = {  # field: the SampleParams scale that multiplies it
    "m_body": "mass_scale", "m_wheel": "mass_scale", "I_pitch": "inertia_scale",
    "I_roll": "inertia_scale", "I_yaw": "inertia_scale", "J_wheel": "inertia_scale", "l": "l_scale",
}
CHANNELS = ("pitch", "gyro", "accel", "torque")  # the order of SampleParams.sensor_noise/bias


def draws(key, dist=mc.Distributions(), scenario="random"):
    keys = jax.random.split(key, N)
    return jax.jit(jax.vmap(lambda k: mc.sample_params(k, dist, scenario)))(keys)


def test_perturbed_robot_scales_each_group_within_its_range(key):
    dist = mc.Distributions(mass_rel=0.1, inertia_rel=0.2, l_rel=0.05)
    p = draws(key, dist)
    robots = jax.vmap(lambda q: mc.perturbed_robot(q, P))(p)
    rel = {"mass_scale": 0.1, "inertia_scale": 0.2, "l_scale": 0.05}
    for field, nominal in P._asdict().items():
        value = np.asarray(getattr(robots, field))
        if field not in SCALED:  # r, l_imu, track, K_wheel, limits and g are the nominal robot's
            np.testing.assert_array_equal(value, nominal, err_msg=field)
            continue
        scale = np.asarray(getattr(p, SCALED[field]))
        np.testing.assert_allclose(value, nominal * scale, rtol=1e-15, err_msg=field)
        x = rel[SCALED[field]]
        assert np.all(np.abs(scale - 1.0) <= x) and np.max(np.abs(scale - 1.0)) > 0.95 * x, field
        # uniform on [1 − x, 1 + x]: mean 1, standard deviation x/√3 (5 standard errors)
        assert abs(scale.mean() - 1.0) < 5 * x / math.sqrt(3 * N), field
        assert abs(scale.std() - x / math.sqrt(3)) < 0.1 * x / math.sqrt(3), field
    # the three groups are independent draws
    c = np.corrcoef([np.asarray(p.mass_scale), np.asarray(p.inertia_scale), np.asarray(p.l_scale)])
    assert np.max(np.abs(c - np.eye(3))) < 0.1
    # no perturbation: the nominal robot exactly
    q = draws(key, mc.Distributions(mass_rel=0.0, inertia_rel=0.0, l_rel=0.0))
    same = mc.perturbed_robot(jax.tree.map(lambda x: x[0], q), P)
    assert all(float(a) == float(b) for a, b in zip(same, P))


def test_sample_sensors_maps_every_draw_to_its_channel(key):
    dist = mc.Distributions(noise_scale=(0.5, 2.0), bias_scale=(0.0, 1.0))
    p = draws(key, dist)
    s = jax.vmap(mc.sample_sensors)(p)
    base = realistic_sensors()
    noise = np.asarray(p.noise_scale)[:, None] * np.asarray(p.sensor_noise)
    bias = np.asarray(p.bias_scale)[:, None] * np.asarray(p.sensor_bias)
    for j, ch in enumerate(CHANNELS):
        np.testing.assert_array_equal(np.asarray(getattr(s, f"{ch}_noise")), noise[:, j], err_msg=ch)
        np.testing.assert_array_equal(np.asarray(getattr(s, f"{ch}_bias")), bias[:, j], err_msg=ch)
        lo, hi = getattr(dist, f"{ch}_noise")
        raw = np.asarray(p.sensor_noise[:, j])
        assert raw.min() >= lo * (1 - 1e-6) and raw.max() <= hi * (1 + 1e-6), ch
        # log-uniform: the median is the geometric mean of the range
        assert abs(math.log(np.median(raw)) - 0.5 * (math.log(lo) + math.log(hi))) < 0.1 * math.log(
            hi / lo), ch
        b = np.asarray(p.sensor_bias[:, j])
        lo_b, hi_b = getattr(dist, f"{ch}_bias")
        assert np.all((np.abs(b) >= lo_b * (1 - 1e-6)) & (np.abs(b) <= hi_b * (1 + 1e-6))), ch
        assert 0.4 < np.mean(b > 0) < 0.6, ch  # a random sign
    for name in ("imu_delay", "encoder_delay", "torque_delay"):
        np.testing.assert_array_equal(np.asarray(getattr(s, name)), np.asarray(p.sensor_delay))
    delays = np.asarray(p.sensor_delay)
    assert set(np.unique(delays)) == {0.0, 1.0, 2.0, 3.0}  # whole periods, every value drawn
    cpr = np.asarray(s.counts_per_rev)
    np.testing.assert_array_equal(cpr, np.asarray(p.encoder_cpr))
    assert np.all(cpr == np.round(cpr)) and cpr.min() >= 1024 and cpr.max() <= 262144
    np.testing.assert_array_equal(np.asarray(s.attitude_time_constant),
                                  np.asarray(p.attitude_time_constant))
    # the study stresses the simple, ungated attitude filter (realistic_sensors() gates it)
    assert base.attitude_accel_gate > 0 and float(jnp.max(jnp.abs(s.attitude_accel_gate))) == 0.0
    # the channels the example does not draw keep realistic_sensors()' values
    for name in ("torque_gain_error", "gyro_bias_walk", "encoder_period", "torque_resolution"):
        np.testing.assert_array_equal(np.asarray(getattr(s, name)), getattr(base, name), err_msg=name)
    # noise_scale 0 silences every noise channel; bias_scale 0 every bias
    quiet = jax.vmap(mc.sample_sensors)(draws(key, mc.Distributions(noise_scale=(0.0, 0.0),
                                                                    bias_scale=(0.0, 0.0))))
    for ch in CHANNELS:
        assert float(jnp.max(jnp.abs(getattr(quiet, f"{ch}_noise")))) == 0.0
        assert float(jnp.max(jnp.abs(getattr(quiet, f"{ch}_bias")))) == 0.0
