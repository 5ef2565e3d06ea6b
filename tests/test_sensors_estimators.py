import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control import estimators as est
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import (
    IDEAL_SENSORS,
    PlantKinematics,
    delay,
    ideal_measurement,
    imu_acceleration,
    measure,
    quantize,
    realistic_sensors,
)

P = paper_robot()


def random_kinematics(key, vertical=True):
    k = jax.random.normal(key, (12,))
    kin = PlantKinematics(
        x=k[0], y=k[1], yaw=0.1 * k[2], v=k[3], chassis_acc=3 * k[4],
        vertical_acc=(5 * k[5] if vertical else 0.0), pitch=0.4 * k[6], pitch_rate=2 * k[7],
        pitch_acc=20 * k[8], yaw_rate=k[9], wheel_angle=jnp.stack([k[10], k[11]]),
        wheel_rate=jnp.stack([k[3], k[3]]) / P.r, wheel_torque=jnp.array([1.0, -2.0]),
        airborne=False, imu_acc=jnp.zeros(2),
    )
    return kin._replace(imu_acc=imu_acceleration(kin.pitch, kin.pitch_rate, kin.pitch_acc,
                                                 kin.chassis_acc, kin.vertical_acc, P.l_imu, P.g))


def test_imu_follows_eq_7(key):
    for k in jax.random.split(key, 10):
        kin = random_kinematics(k, vertical=False)
        a = ideal_measurement(kin, P).imu_acc
        th, dth, ddth, vdot = kin.pitch, kin.pitch_rate, kin.pitch_acc, kin.chassis_acc
        assert float(a[0]) == pytest.approx(
            float(P.l_imu * ddth + P.g * jnp.sin(th) + vdot * jnp.cos(th)), rel=1e-12)
        assert float(a[1]) == pytest.approx(
            float(-P.l_imu * dth**2 - P.g * jnp.cos(th) + vdot * jnp.sin(th)), rel=1e-12)
    np.testing.assert_allclose(imu_acceleration(0.0, 0.0, 0.0, 0.0, 0.0, P.l_imu, P.g),
                               [0.0, -P.g], atol=1e-15)


def test_perfect_sensors_invert_to_true_chassis_acceleration(key):
    for k in jax.random.split(key, 10):
        kin = random_kinematics(k, vertical=True)  # vertical axle acceleration cancels too
        m = ideal_measurement(kin, P)
        vdot = est.chassis_acceleration(m.imu_acc, m.pitch, m.pitch_rate, kin.pitch_acc, P.l_imu)
        assert float(vdot) == pytest.approx(float(kin.chassis_acc), abs=1e-12)


def test_encoders_are_relative_and_quantised(key):
    kin = random_kinematics(key)
    m = ideal_measurement(kin, P)
    np.testing.assert_allclose(m.encoder, kin.wheel_angle - kin.pitch)
    cpr = 4096.0
    q = quantize(m.encoder, cpr)
    assert float(jnp.max(jnp.abs(q - m.encoder))) <= np.pi / cpr + 1e-15
    np.testing.assert_allclose(q / (2 * np.pi / cpr), jnp.round(q / (2 * np.pi / cpr)), atol=1e-9)
    # straight-through gradient keeps the feedback path differentiable
    assert float(jax.grad(lambda a: quantize(a, cpr))(0.3)) == 1.0
    np.testing.assert_array_equal(quantize(m.encoder, 0.0), m.encoder)


def test_noise_comes_from_the_key_and_delay_picks_previous(key):
    kin = random_kinematics(key)
    cfg = realistic_sensors()
    a, b = measure(kin, P, cfg, key), measure(kin, P, cfg, key)
    c = measure(kin, P, cfg, jax.random.fold_in(key, 1))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a.imu_acc, c.imu_acc)
    ideal = measure(kin, P, IDEAL_SENSORS, key)
    np.testing.assert_allclose(ideal.imu_acc, ideal_measurement(kin, P).imu_acc)
    d = delay(a, c, cfg)  # every flag is 1 in the realistic set
    assert all(np.array_equal(x, y) for x, y in zip(d, c))
    d0 = delay(a, c, IDEAL_SENSORS)
    assert all(np.array_equal(x, y) for x, y in zip(d0, a))
    biased = measure(kin, P, IDEAL_SENSORS._replace(gyro_bias=0.01, torque_bias=0.5), key)
    assert float(biased.pitch_rate - kin.pitch_rate) == pytest.approx(0.01)
    np.testing.assert_allclose(biased.motor_torque - kin.wheel_torque, 0.5)


def test_slip_ratio_eq_4():
    assert float(est.slip_ratio(1.0, 1.25 / P.r, P.r)) == pytest.approx(0.25 / 1.25)
    assert float(est.slip_ratio(-1.0, -0.5 / P.r, P.r)) == pytest.approx(0.5)
    assert np.isfinite(float(est.slip_ratio(0.0, 0.0, P.r)))


def test_slip_ratio_observer_survives_zero_wheel_speed():
    """Eq. (5) divides by ω; a balancing TWIP's ω crosses zero. The guard freezes the observer."""
    w = jnp.linspace(-2.0, 2.0, 401)  # includes exactly 0
    m = P.m_body + 2 * P.m_wheel

    def rate(w, lam):
        return est.slip_ratio_observer_rate(lam, w, 5.0, 1.0, m, 2 * P.J_wheel, P.r)

    r = jax.vmap(rate, (0, None))(w, 0.1)
    assert bool(jnp.all(jnp.isfinite(r)))
    assert float(jnp.max(jnp.abs(jnp.where(jnp.abs(w) < 1.0, r, 0.0)))) == 0.0
    g = jax.vmap(jax.grad(rate), (0, None))(w, 0.1)
    assert bool(jnp.all(jnp.isfinite(g)))
    # away from zero it is eq. (5) verbatim
    expect = -5.0 / 2.0 * 0.1 + (1 + 2 * P.J_wheel / (m * P.r**2)) * 5.0 / 2.0 - 1.0 / (m * P.r**2 * 2.0)
    assert float(rate(2.0, 0.1)) == pytest.approx(expect)


def test_eq_12_by_hand(key):
    k = jax.random.uniform(key, (200, 5), minval=-1, maxval=1)
    force, th, dth, ddth = 50 * k[:, 0], 0.5 * k[:, 1], 3 * k[:, 2], 30 * k[:, 3]
    alpha = 0.05 + 0.95 * (k[:, 4] + 1) / 2
    got = est.max_transmissible_torque(force, th, dth, ddth, alpha, P)
    mb, mw, jw, l, r = P.m_body, P.m_wheel, P.J_wheel, P.l, P.r
    expect = (2 * jw / (alpha * (mb + 2 * mw) * r) + r) * force + (2 * jw / (alpha * (mb + 2 * mw) * r)) * (
        mb * l * dth**2 * np.sin(th) - mb * l * ddth * np.cos(th))
    np.testing.assert_allclose(got, expect, rtol=1e-12)
    # eq. (11) and eq. (12) are inverse to each other (our derivation check)
    tau = est.max_transmissible_torque(force, th, dth, ddth, alpha, P)
    np.testing.assert_allclose(est.acceleration_ratio(force, tau, th, dth, ddth, P), alpha, rtol=1e-9)
    # eq. (10)
    assert float(est.driving_force(10.0, 20.0, P)) == pytest.approx((10.0 - 2 * P.J_wheel * 20.0) / P.r)


def test_slip_indicator_eq_6():
    eta = est.slip_indicator(1.0, jnp.array([1.0 / P.r, 0.0]), P.r, P.wheel_acc_max)
    np.testing.assert_allclose(eta, [0.0, 1.0 / (P.r * P.wheel_acc_max)])
