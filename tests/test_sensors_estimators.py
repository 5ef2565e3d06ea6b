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
    init_history,
    init_sensor_state,
    measure,
    push_history,
    quantize,
    realistic_sensors,
)

P = paper_robot()
DT = 1e-3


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
    st = init_sensor_state(kin, cfg)
    (a, _), (b, _) = measure(kin, P, cfg, key, st, DT), measure(kin, P, cfg, key, st, DT)
    c, _ = measure(kin, P, cfg, jax.random.fold_in(key, 1), st, DT)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not np.array_equal(a.imu_acc, c.imu_acc)
    ideal, _ = measure(kin, P, IDEAL_SENSORS, key, init_sensor_state(kin, IDEAL_SENSORS), DT)
    for x, y in zip(ideal, ideal_measurement(kin, P)):
        np.testing.assert_allclose(x, y, atol=1e-15)
    # The delay line: newest first; each group delivers its own number of periods back.
    history = push_history(push_history(init_history(a), c), b)  # b newest, then c, then a
    d = delay(history, cfg)  # every delay is 1 period in the realistic set
    assert all(np.array_equal(x, y) for x, y in zip(d, c))
    assert all(np.array_equal(x, y) for x, y in zip(delay(history, IDEAL_SENSORS), b))
    mixed = delay(history, IDEAL_SENSORS._replace(imu_delay=2.0, encoder_delay=3.0, torque_delay=0.0))
    np.testing.assert_array_equal(mixed.pitch, a.pitch)
    np.testing.assert_array_equal(mixed.encoder, a.encoder)  # 3 back: the initial copies of a
    np.testing.assert_array_equal(mixed.motor_torque, b.motor_torque)
    biased, _ = measure(kin, P, IDEAL_SENSORS._replace(gyro_bias=0.01, torque_bias=0.5, pitch_bias=0.02),
                        key, init_sensor_state(kin, IDEAL_SENSORS._replace(gyro_bias=0.01)), DT)
    assert float(biased.pitch_rate - kin.pitch_rate) == pytest.approx(0.01)
    assert float(biased.pitch - kin.pitch) == pytest.approx(0.02)
    np.testing.assert_allclose(biased.motor_torque - kin.wheel_torque, 0.5)
    # each channel draws its own noise: the two wheels' torques, the two gyros, a_x and a_z
    noisy = IDEAL_SENSORS._replace(torque_noise=0.1, gyro_noise=0.1, accel_noise=0.1)
    m, _ = measure(kin, P, noisy, key, init_sensor_state(kin, noisy), DT)
    exact = ideal_measurement(kin, P)
    for noise in (m.motor_torque - exact.motor_torque, m.imu_acc - exact.imu_acc,
                  jnp.stack([m.pitch_rate - exact.pitch_rate, m.yaw_rate - exact.yaw_rate])):
        assert np.all(np.asarray(noise) != 0.0) and float(noise[0]) != float(noise[1])
    # ... with the configured spreads (4000 draws: the sample σ within 10 %)
    draws = jax.jit(jax.vmap(lambda k: measure(kin, P, noisy, k, init_sensor_state(kin, noisy), DT)[0]))(
        jax.random.split(key, 4000))
    for reading, ideal_value in ((draws.motor_torque, exact.motor_torque), (draws.imu_acc, exact.imu_acc),
                                 (draws.pitch_rate, exact.pitch_rate), (draws.yaw_rate, exact.yaw_rate)):
        np.testing.assert_allclose(np.std(np.asarray(reading - ideal_value), axis=0), 0.1, rtol=0.1)
    # the torque sensor's gain error scales the true torque: (1 + e) τ
    gain, _ = measure(kin, P, IDEAL_SENSORS._replace(torque_gain_error=0.1), key, st, DT)
    np.testing.assert_allclose(gain.motor_torque, 1.1 * np.asarray(exact.motor_torque), rtol=1e-15)


def _standstill(pitch=0.0):
    zero = jnp.zeros(())
    kin = PlantKinematics(
        x=zero, y=zero, yaw=zero, v=zero, chassis_acc=zero, vertical_acc=zero, pitch=zero + pitch,
        pitch_rate=zero, pitch_acc=zero, yaw_rate=zero, wheel_angle=jnp.zeros(2),
        wheel_rate=jnp.zeros(2), wheel_torque=jnp.zeros(2), airborne=False, imu_acc=jnp.zeros(2))
    return kin._replace(imu_acc=imu_acceleration(kin.pitch, 0.0, 0.0, 0.0, 0.0, P.l_imu, P.g))


def _filter_run(cfg, n, key, kin):
    def body(state, k):
        m, state = measure(kin, P, cfg, jax.random.fold_in(key, k), state, DT)
        return state, m.pitch - kin.pitch

    return jax.jit(lambda: jax.lax.scan(body, init_sensor_state(kin, cfg), jnp.arange(n))[1])()


def test_complementary_filter_pitch_error_statistics(key):
    """The documented AR(1) statistics of :func:`attitude_filter` at standstill."""
    tau, sg, sa = 0.05, 0.02, 0.2
    cfg = IDEAL_SENSORS._replace(attitude_time_constant=tau, gyro_noise=sg, accel_noise=sa)
    err = np.asarray(_filter_run(cfg, 200_000, key, _standstill()))[2000:]
    gamma = tau / (tau + DT)
    var = (gamma**2 * DT**2 * sg**2 + (1 - gamma) ** 2 * sa**2 / P.g**2) / (1 - gamma**2)
    assert abs(err.mean()) < 5 * np.sqrt(var * (1 + gamma) / (1 - gamma) / err.size)
    assert err.var() == pytest.approx(var, rel=0.05)
    lag1 = np.corrcoef(err[:-1], err[1:])[0, 1]
    assert lag1 == pytest.approx(gamma, abs=0.005)  # coloured: white noise would give 0
    assert lag1 > 0.9
    # A constant gyro bias b is integrated over the filter's memory: mean error b τ_a.
    b = 0.01
    cfg_b = IDEAL_SENSORS._replace(attitude_time_constant=tau, gyro_bias=b)
    err_b = np.asarray(_filter_run(cfg_b, 2000, key, _standstill(0.05)))
    assert err_b[-1] == pytest.approx(b * tau, rel=1e-3)
    # Forward chassis acceleration tilts the specific force back: −atan(V̇ / g) in steady state.
    zero = jnp.zeros(())
    acc = _standstill()._replace(chassis_acc=zero + 1.0)
    acc = acc._replace(imu_acc=imu_acceleration(zero, zero, zero, acc.chassis_acc, zero, P.l_imu, P.g))
    err_a = np.asarray(_filter_run(IDEAL_SENSORS._replace(attitude_time_constant=tau), 2000, key, acc))
    assert err_a[-1] == pytest.approx(-np.arctan(1.0 / P.g), rel=1e-6)  # reads as leaning back


def test_gyro_bias_walks_with_the_documented_spread(key):
    walk = 0.01
    cfg = IDEAL_SENSORS._replace(gyro_bias_walk=walk)
    kin = _standstill()

    def final_bias(k):
        def body(state, i):
            _, state = measure(kin, P, cfg, jax.random.fold_in(k, i), state, DT)
            return state, None
        return jax.lax.scan(body, init_sensor_state(kin, cfg), jnp.arange(1000))[0].gyro_bias

    b = np.asarray(jax.jit(jax.vmap(final_bias))(jax.random.split(key, 400)))
    assert b.std() == pytest.approx(walk * np.sqrt(1000 * DT), rel=0.1)  # σ √t after t = 1 s


def test_encoders_wrap_and_torque_is_quantised(key):
    kin = random_kinematics(key)._replace(wheel_angle=jnp.array([20.0, -20.0]), pitch=jnp.zeros(()))
    cfg = IDEAL_SENSORS._replace(encoder_period=2 * np.pi, torque_resolution=0.25)
    m, _ = measure(kin, P, cfg, key, init_sensor_state(kin, cfg), DT)
    np.testing.assert_allclose(m.encoder, np.mod([20.0, -20.0], 2 * np.pi), atol=1e-12)
    assert np.all((np.asarray(m.encoder) >= 0) & (np.asarray(m.encoder) < 2 * np.pi))
    np.testing.assert_allclose(m.motor_torque, [1.0, -2.0])  # on the grid already
    kin = kin._replace(wheel_torque=jnp.array([1.1, -2.2]))
    m, _ = measure(kin, P, cfg, key, init_sensor_state(kin, cfg), DT)
    np.testing.assert_allclose(m.motor_torque, [1.0, -2.25])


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
    np.testing.assert_allclose(est.acceleration_ratio(force, tau, th, dth, ddth, P), alpha,
                               rtol=3e-13)  # measured 2.6e-14
    # eq. (10)
    assert float(est.driving_force(10.0, 20.0, P)) == pytest.approx((10.0 - 2 * P.J_wheel * 20.0) / P.r)


def test_slip_indicator_eq_6():
    eta = est.slip_indicator(1.0, jnp.array([1.0 / P.r, 0.0]), P.r, P.wheel_acc_max)
    np.testing.assert_allclose(eta, [0.0, 1.0 / (P.r * P.wheel_acc_max)])


def test_accelerometer_tilt_is_atan2_of_the_specific_force():
    """At rest a physical accelerometer reads f = (−g sinθ, g cosθ); the series form is atan2."""
    from twipjax.dynamics.sensors import accelerometer_pitch, specific_force_from_eq7

    th = np.linspace(-np.pi / 2, np.pi / 2, 2001)
    a = jax.vmap(lambda t: imu_acceleration(t, 0.0, 0.0, 0.0, 0.0, P.l_imu, P.g))(th)
    f = jax.vmap(lambda x, t: specific_force_from_eq7(x, t, P.g))(a, th)
    np.testing.assert_allclose(f[:, 0], -P.g * np.sin(th), atol=1e-12)
    np.testing.assert_allclose(f[:, 1], P.g * np.cos(th), atol=1e-12)
    got = np.asarray(jax.vmap(accelerometer_pitch)(f))
    within = np.abs(th) <= np.radians(50)
    assert np.abs(got - th)[within].max() < 1e-11
    assert np.abs(got - th).max() < 1e-7
    # an arbitrary magnitude (the tilt is a direction) and the atan2 of any reading
    rng = np.random.default_rng(0)
    fx, fz = rng.normal(size=500), np.abs(rng.normal(size=500)) + 0.5
    np.testing.assert_allclose(jax.vmap(accelerometer_pitch)(jnp.stack([fx, fz], 1)),
                               np.arctan2(-fx, fz), rtol=0, atol=4e-8)  # measured 3.7e-9
    assert float(accelerometer_pitch(jnp.zeros(2))) == 0.0  # free fall: bounded


def test_accelerometer_trust_gate_is_flat_then_linear_then_closed():
    from twipjax.dynamics.sensors import accel_trust

    def trust(magnitude, gate=2.0, angle=0.3):  # a specific force of |f| = magnitude, any tilt
        f = jnp.array([-magnitude * np.sin(angle), magnitude * np.cos(angle)])
        return float(accel_trust(f, gate, P.g))

    assert trust(P.g) == 1.0 and trust(P.g + 0.99) == 1.0 and trust(P.g - 0.99) == 1.0  # |d| <= G/2
    assert trust(P.g + 1.5) == pytest.approx(0.5, abs=1e-12)  # linear between G/2 and G
    assert trust(P.g - 1.5) == pytest.approx(0.5, abs=1e-12)
    assert trust(P.g + 1.8) == pytest.approx(0.2, abs=1e-12)
    assert trust(P.g + 2.0) == 0.0 and trust(0.0) == 0.0 and trust(40.0) == 0.0  # fall, spike
    assert trust(0.0, gate=0.0) == 1.0 and trust(40.0, gate=0.0) == 1.0  # no gate: always
    assert trust(P.g + 3.0, gate=8.0) == 1.0 and trust(P.g + 6.0, gate=8.0) == 0.5  # scales with G
    assert trust(P.g + 0.5, gate=0.5) == 0.0  # a gate below 1 m/s² gates too
    assert trust(P.g + 0.375, gate=0.5) == pytest.approx(0.5, abs=1e-12)


def test_gated_filter_integrates_the_gyro_alone_when_the_gate_is_closed(key):
    from twipjax.dynamics.sensors import accelerometer_pitch, attitude_filter

    prev, rate, force = jnp.asarray(0.02), jnp.asarray(0.3), jnp.array([-3.0, 9.0])
    tau = 0.5
    gamma = tau / (tau + DT)
    plain = float(attitude_filter(prev, rate, force, tau, DT))
    assert plain == float(gamma * (prev + rate * DT) + (1 - gamma) * accelerometer_pitch(force))
    assert float(attitude_filter(prev, rate, force, tau, DT, 1.0)) == plain  # bit for bit
    # also where γ < 1/2 (τ_a < dt), where 1 − (1 − γ)·1 rounds differently from γ: w = 1 is γ itself
    fast = 1e-4
    g_fast = fast / (fast + DT)
    assert 1.0 - (1.0 - g_fast) != g_fast
    far = jnp.asarray(-1.0)  # an estimate far from the accelerometer's tilt, so the ulp shows
    assert float(attitude_filter(far, rate, force, fast, DT, 1.0)) == float(
        g_fast * (far + rate * DT) + (1 - g_fast) * accelerometer_pitch(force))
    assert float(attitude_filter(prev, rate, force, tau, DT, 0.0)) == pytest.approx(
        float(prev + rate * DT), abs=1e-15)  # the gyro alone
    half = float(attitude_filter(prev, rate, force, tau, DT, 0.5))
    expected = (1 - 0.5 * (1 - gamma)) * (prev + rate * DT) + 0.5 * (1 - gamma) * accelerometer_pitch(
        force)
    assert half == pytest.approx(float(expected), abs=1e-15)
    # at standstill (|f| = g) the gated filter is the plain one, sample for sample, to rounding
    # (XLA may contract the filter's multiply-adds differently once the gate is a runtime value)
    cfg = IDEAL_SENSORS._replace(attitude_time_constant=0.05, gyro_noise=0.02, accel_noise=0.02)
    np.testing.assert_allclose(
        np.asarray(_filter_run(cfg._replace(attitude_accel_gate=2.0), 500, key, _standstill(0.1))),
        np.asarray(_filter_run(cfg, 500, key, _standstill(0.1))), rtol=1e-12, atol=1e-15)
    # in free fall the plain filter is pulled to the (undefined) accelerometer tilt, 0; the gated
    # one keeps its estimate
    fall = _standstill(0.2)._replace(vertical_acc=jnp.asarray(-P.g))
    fall = fall._replace(imu_acc=imu_acceleration(fall.pitch, 0.0, 0.0, 0.0, -P.g, P.l_imu, P.g))
    plain = np.asarray(_filter_run(IDEAL_SENSORS._replace(attitude_time_constant=0.05), 500, key, fall))
    gated = np.asarray(_filter_run(IDEAL_SENSORS._replace(attitude_time_constant=0.05,
                                                          attitude_accel_gate=2.0), 500, key, fall))
    assert abs(plain[-1] + 0.2) < 1e-3  # the estimate collapsed to 0: error −θ
    assert np.max(np.abs(gated)) < 1e-12


@pytest.mark.slow
def test_flight_and_landing_do_not_enter_the_gated_pitch_estimate():
    """Off the paper's step (full model, ideal sensors but the 0.5 s attitude filter), the pitch
    estimate's error grows by less than 0.5° beyond its value at take-off, from take-off to 0.3 s
    after landing, with the gate of ``realistic_sensors()``, against more than 10° for the
    simple filter (measured 0.03° and 26.5°). (Before take-off both carry the filter's usual
    tilt error from the chassis acceleration, about 2.4° here; after landing the gated one
    resumes its correction.)"""
    from twipjax import sim
    from twipjax.control.controller import paper_controller
    from twipjax.scenarios import paper_scenario

    jax.config.update("jax_enable_x64", True)
    data, _ = paper_scenario("step_down", P)
    ctrl = paper_controller("proposed")
    run = jax.jit(lambda s: sim.simulate("full", data.initial_state, data.reference, P,
                                         data.surface, ctrl, s, jax.random.PRNGKey(0)))
    gate = realistic_sensors().attitude_accel_gate
    moved = {}
    for g in (gate, 0.0):
        traj = run(IDEAL_SENSORS._replace(attitude_time_constant=0.5, attitude_accel_gate=g))
        t = np.asarray(traj.t)
        air = np.flatnonzero(np.asarray(traj.normal_force) <= 0)
        assert 0.15 < t[air[-1]] - t[air[0]] < 0.2  # the flight
        err = np.degrees(np.asarray(traj.measurement.pitch) - np.asarray(traj.pitch))
        window = (t >= t[air[0]]) & (t <= t[air[-1]] + 0.3)
        moved[g] = float(np.max(np.abs(err[window])) - abs(err[air[0] - 1]))
    assert moved[gate] < 0.5 and moved[0.0] > 10.0, moved


@pytest.mark.parametrize("field,value,match", [
    ("gyro_noise", -0.1, ">= 0"), ("attitude_accel_gate", -1.0, ">= 0"),
    ("pitch_noise", float("nan"), "finite"),
    ("imu_delay", 1.5, "whole periods"), ("encoder_delay", 4.0, "whole periods"),
    ("torque_gain_error", -1.0, "> -1"), ("counts_per_rev", "many", "real scalar"),
])
def test_bad_sensor_configurations_are_refused(field, value, match):
    from twipjax.dynamics.sensors import validate_sensors

    with pytest.raises(ValueError, match=match):
        validate_sensors(realistic_sensors()._replace(**{field: value}))
    ok = validate_sensors(realistic_sensors()._replace(gyro_bias=-0.01))  # biases may be negative
    assert ok.gyro_bias == -0.01 and validate_sensors(IDEAL_SENSORS) == IDEAL_SENSORS
