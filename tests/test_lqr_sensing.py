"""The LQR + traction law's sensing and torque assembly (control/lqr.py) period by period, on
hand-made measurement sequences, against the closed forms of its module docstring.

Each test drives ``lqr_step`` directly (no plant): the relative encoders' increments and the gyro
give the wheel rate ``ω = Δφ_rel / dt + θ̇``, the wheel speed ``V_w = r (ω_L + ω_R) / 2``, its
first-order low-pass ``V̄_w`` (step response ``1 − (τ_w / (τ_w + dt))^k``), the complementary
filter ``V̂`` (with the accelerometer alone, ``a τ_V (1 − (1 − dt/τ_V)^k)``), the slip ratio over
the larger speed floored at ``v₀``, the traction gate, and ``τ = τ_bal + g τ_vel`` split by the
yaw command and clipped at the motor limit.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control.interface import Reference
from twipjax.control.lqr import (
    LQRState,
    lqr_init,
    lqr_params,
    lqr_step,
    traction_gate,
    validate_lqr,
)
from twipjax.dynamics.sensors import Measurement

P = lqr_params()
DT = P.dt
R = P.wheel_radius
G = 9.81
EXACT = 1e-12  # relative: the same arithmetic in another order
FILTER = 1e-10  # relative: a recurrence of 100 periods against its closed form


def meas(encoder=(0.0, 0.0), pitch=0.0, pitch_rate=0.0, yaw_rate=0.0, imu_acc=None):
    """A measurement; by default the accelerometer reads gravity only (V̇ = 0 from eq. (7))."""
    if imu_acc is None:
        # a_x cosθ + a_z sinθ = V̇ + l (θ̈ cosθ − θ̇² sinθ) with V̇ = θ̈ = 0
        s, c = math.sin(pitch), math.cos(pitch)
        imu_acc = (-(G + P.imu_offset * pitch_rate**2) * s / c, G)
    return Measurement(imu_acc=jnp.asarray(imu_acc, float), pitch=jnp.asarray(pitch, float),
                       pitch_rate=jnp.asarray(pitch_rate, float),
                       yaw_rate=jnp.asarray(yaw_rate, float),
                       encoder=jnp.asarray(encoder, float), motor_torque=jnp.zeros(2))


def state(encoder=(0.0, 0.0), pitch_rate=0.0, wheel_speed=0.0, velocity=0.0, vel_integral=0.0,
          yaw_integral=0.0):
    f = lambda x: jnp.asarray(x, float)  # noqa: E731
    return LQRState(f(encoder), f(pitch_rate), f(wheel_speed), f(velocity), f(vel_integral),
                    f(yaw_integral))


def ref(v_ref=0.0, yaw_rate_ref=0.0):
    return Reference(jnp.asarray(v_ref, float), jnp.asarray(yaw_rate_ref, float))


def encoder_increment(v_wheel, pitch_rate):
    """Δφ_rel of both wheels in one period for wheel speed ``v_wheel`` (the gyro adds θ̇)."""
    return DT * (v_wheel / R - pitch_rate)


def test_the_first_period_measures_the_known_wheel_rates():
    """``lqr_init`` back-projects the encoders by ``dt (ω − θ̇)``: the first period, reading the
    same encoders and gyro, measures exactly the wheel rates it was given (relative encoders:
    ``ω = Δφ_rel / dt + θ̇``). V̄_w and V̂ start at ``r mean(ω)``, so at steady state nothing
    moves: no slip, gate open, and the integrals start at 0."""
    w = (8.0, 12.0)  # rad/s, left and right
    m = meas(encoder=(1.0, 2.0), pitch_rate=0.4)
    s0 = lqr_init(m, P, wheel_rate=w)
    assert float(s0.vel_integral) == 0.0 and float(s0.yaw_integral) == 0.0
    assert float(s0.pitch_rate) == 0.4
    v = R * 10.0  # V_w = r (ω_L + ω_R) / 2
    assert float(s0.wheel_speed) == pytest.approx(v, rel=EXACT)
    assert float(s0.velocity) == pytest.approx(v, rel=EXACT)
    s1, _, info = lqr_step(s0, m, ref(v_ref=1.0), P, 0.0)
    assert float(info.v_wheel) == pytest.approx(v, rel=EXACT)
    assert float(info.wheel_speed) == pytest.approx(v, rel=EXACT)
    assert float(info.velocity) == pytest.approx(v, rel=EXACT)
    assert float(info.slip_ratio) == pytest.approx(0.0, abs=EXACT)
    assert float(info.traction_gate) == 1.0
    assert float(s1.vel_integral) == pytest.approx(DT * (v - 1.0), rel=EXACT)
    np.testing.assert_array_equal(np.asarray(s1.encoder), np.asarray(m.encoder))
    # the default: wheels at rest
    s0 = lqr_init(meas(encoder=(1.0, 2.0), pitch_rate=0.4), P)
    np.testing.assert_allclose(np.asarray(s0.encoder), [1.0 + DT * 0.4, 2.0 + DT * 0.4],
                               rtol=EXACT)
    assert float(s0.wheel_speed) == 0.0 and float(s0.velocity) == 0.0


def test_wheel_rate_is_the_encoder_increment_plus_the_gyro():
    """The encoders measure the wheel relative to the body: a body pitching at θ̇ over wheels
    that hold still (ω = 0) turns the relative angle by −θ̇ dt, and the law must read ω = 0; one
    wheel turning alone reads half the wheel speed."""
    th_dot = 0.7
    s = state(encoder=(0.0, 0.0), pitch_rate=th_dot)
    _, _, info = lqr_step(s, meas(encoder=(-DT * th_dot, -DT * th_dot), pitch_rate=th_dot),
                          ref(), P, 0.0)
    assert float(info.v_wheel) == pytest.approx(0.0, abs=1e-12)
    _, _, info = lqr_step(state(), meas(encoder=(DT * 10.0, 0.0)), ref(), P, 0.0)
    assert float(info.v_wheel) == pytest.approx(R * 5.0, rel=EXACT)


def test_encoder_increments_unwrap_across_the_period():
    """An encoder that wraps at 2π (``encoder_period``) from π − 0.01 to −π + 0.01 turned
    +0.02 rad, 20 rad/s; with no wrap period (0) the same readings are a −2π + 0.02 jump."""
    prev = (math.pi - 0.01, math.pi - 0.01)
    new = (-math.pi + 0.01, -math.pi + 0.01)
    _, _, info = lqr_step(state(encoder=prev), meas(encoder=new), ref(), P, 0.0)
    assert float(info.v_wheel) == pytest.approx(R * 0.02 / DT, rel=1e-9)
    raw = validate_lqr(P._replace(encoder_period=0.0))
    _, _, info = lqr_step(state(encoder=prev), meas(encoder=new), ref(), raw, 0.0)
    assert float(info.v_wheel) == pytest.approx(R * (0.02 - 2 * math.pi) / DT, rel=1e-9)


def _run(params, n, v_wheel=0.0, imu_x=0.0, v_ref=0.0):
    """``n`` periods from rest with the wheels at ``v_wheel`` from the first period on and the
    accelerometer reading ``imu_x`` forward (pitch 0); (V_w, V̄_w, V̂, λ̂, g, ξ) per period."""
    s = lqr_init(meas(), params)
    enc = np.zeros(2)
    out = []
    for _ in range(n):
        enc = enc + encoder_increment(v_wheel, 0.0)
        s, _, info = lqr_step(s, meas(encoder=enc, imu_acc=(imu_x, G)), ref(v_ref), params, 0.0)
        out.append([float(info.v_wheel), float(info.wheel_speed), float(info.velocity),
                    float(info.slip_ratio), float(info.traction_gate), float(s.vel_integral)])
    return np.array(out)


def test_the_slip_estimate_low_passes_the_wheel_speed():
    """A wheel speed stepping to V_w at the first period: the velocity loop reads the raw V_w at
    once, the slip estimate's V̄_w follows ``V_w (1 − (τ_w / (τ_w + dt))^k)`` (τ_w = 20 ms), V̂
    follows V̄_w through ``V̂_k = V̂_{k−1} + dt/τ_V (V̄_w,k − V̂_{k−1})`` (a still accelerometer),
    and the slip ratio is ``|V̂ − V̄_w| / max(|V̂|, |V̄_w|, v₀)``, gated on the ramp."""
    n, v = 100, 2.0
    out = _run(P, n, v_wheel=v, v_ref=2.0)
    k = np.arange(1, n + 1)
    np.testing.assert_allclose(out[:, 0], v, rtol=1e-9)  # raw V_w
    tau_w = P.wheel_speed_time_constant
    np.testing.assert_allclose(out[:, 1], v * (1 - (tau_w / (tau_w + DT)) ** k), rtol=FILTER)
    vhat = np.zeros(n)
    prev = 0.0
    for i in range(n):
        prev = prev + DT / P.velocity_time_constant * (out[i, 1] - prev)
        vhat[i] = prev
    np.testing.assert_allclose(out[:, 2], vhat, rtol=FILTER)
    lam = np.abs(vhat - out[:, 1]) / np.maximum(np.maximum(np.abs(vhat), np.abs(out[:, 1])),
                                                 P.slip_speed_floor)
    np.testing.assert_allclose(out[:, 3], lam, rtol=FILTER)
    gate = 1 - np.clip((lam - P.slip_threshold) / P.slip_width, 0, 1)
    np.testing.assert_allclose(out[:, 4], gate, rtol=FILTER, atol=1e-15)
    assert out[-1, 3] > 0.5 and out[-1, 4] == 0.0  # a wheel far ahead of V̂: the gate shuts
    # ξ integrates the raw error through the gate: ξ_k = Σ dt g_j (V_w − V_ref) = 0 here
    np.testing.assert_allclose(out[:, 5], 0.0, atol=1e-12)
    # τ_w = 0: no low-pass, V̄_w = V_w from the first period
    out = _run(validate_lqr(P._replace(wheel_speed_time_constant=0.0)), 3, v_wheel=v)
    np.testing.assert_allclose(out[:, 1], v, rtol=1e-9)


def test_the_complementary_filter_integrates_the_accelerometer():
    """Wheels held still, the accelerometer reading a forward V̇ = a: ``V̂_k = (1 − dt/τ_V)
    V̂_{k−1} + dt a``, i.e. ``V̂_k = a τ_V (1 − (1 − dt/τ_V)^k)``; the velocity integral grows by
    ``dt g (V_w − V_ref)`` with the gate read that period."""
    n, a = 100, 0.5
    out = _run(P, n, imu_x=a, v_ref=0.3)
    k = np.arange(1, n + 1)
    tau = P.velocity_time_constant
    np.testing.assert_allclose(out[:, 2], a * tau * (1 - (1 - DT / tau) ** k), rtol=FILTER)
    np.testing.assert_allclose(out[:, 1], 0.0, atol=1e-15)
    np.testing.assert_allclose(out[:, 3], np.abs(out[:, 2]) / P.slip_speed_floor, rtol=FILTER)
    np.testing.assert_allclose(out[:, 5], np.cumsum(DT * out[:, 4] * (0.0 - 0.3)), rtol=FILTER)


@pytest.mark.parametrize("wheel_speed,velocity,expected", [
    (0.05, 0.0, 0.1),    # a wheel 50 mm/s ahead of a standing chassis: 0.05 / v₀ = λ*
    (2.0, 1.5, 0.25),    # driving: over the wheel speed, the larger
    (1.5, 2.0, 0.25),    # braking, the chassis ahead of the wheel: over |V̂|
    (-2.0, -1.5, 0.25),  # reversing: magnitudes
    (0.3, 0.1, 0.4),     # both below the floor: over v₀ = 0.5
])
def test_slip_ratio_over_the_larger_speed_floored(wheel_speed, velocity, expected):
    """Eq. (4) on the filtered speeds, ``|V̂ − V̄_w| / max(|V̂|, |V̄_w|, v₀)`` with v₀ = 0.5 m/s
    (module docstring: a standing robot's slip *ratio* means nothing below it). τ_V is set huge
    so that V̂ holds its value through the period; the wheels turn at V̄_w so it holds too."""
    p = validate_lqr(P._replace(velocity_time_constant=1e12))
    s = state(wheel_speed=wheel_speed, velocity=velocity)
    inc = encoder_increment(wheel_speed, 0.0)
    _, _, info = lqr_step(s, meas(encoder=(inc, inc)), ref(), p, 0.0)
    assert float(info.wheel_speed) == pytest.approx(wheel_speed, rel=1e-9)
    assert float(info.slip_ratio) == pytest.approx(expected, rel=1e-9)
    x = min(max((expected - P.slip_threshold) / P.slip_width, 0.0), 1.0)
    assert float(info.traction_gate) == pytest.approx(1.0 - x, abs=1e-9)


def test_torques_balance_plus_the_gated_velocity_loop_split_by_yaw():
    """``τ = −k_θ θ − k_θ̇ θ̇ + g (−k_e (V_w − V_ref) − k_ξ ξ)``, ``ξ ← ξ + dt g (V_w − V_ref)``,
    ``u_yaw = K_Pψ e + K_Iψ (∫e + dt e)`` with ``e = ψ̇_ref − ψ̇``, and ``(τ_L, τ_R) = (τ − u,
    τ + u) / 2`` clipped at the motor limit. Here λ̂ = 0.2, g = 1/2."""
    p = validate_lqr(P._replace(velocity_time_constant=1e12))
    th, th_dot = 0.02, 0.1
    s = state(pitch_rate=th_dot, wheel_speed=1.0, velocity=0.8, vel_integral=0.3,
              yaw_integral=0.1)
    inc = encoder_increment(1.0, th_dot)
    m = meas(encoder=(inc, inc), pitch=th, pitch_rate=th_dot, yaw_rate=0.2)
    s1, torques, info = lqr_step(s, m, ref(v_ref=1.5, yaw_rate_ref=0.5), p, 0.0)
    g = 0.5
    assert float(info.slip_ratio) == pytest.approx(0.2, rel=1e-9)
    assert float(info.traction_gate) == pytest.approx(g, rel=1e-9)
    k_th, k_e, k_dth, k_xi = np.asarray(P.gains)
    e_v = 1.0 - 1.5
    xi = 0.3 + DT * g * e_v
    tau_bal = -k_th * th - k_dth * th_dot
    tau_vel = -k_e * e_v - k_xi * xi
    tau = tau_bal + g * tau_vel
    e_yaw = 0.5 - 0.2
    yaw_int = 0.1 + DT * e_yaw
    u = P.yaw_gains[0] * e_yaw + P.yaw_gains[1] * yaw_int
    assert float(s1.vel_integral) == pytest.approx(xi, rel=1e-9)
    assert float(s1.yaw_integral) == pytest.approx(yaw_int, rel=EXACT)
    assert float(info.tau_balance) == pytest.approx(tau_bal, rel=EXACT)
    assert float(info.tau_velocity) == pytest.approx(tau_vel, rel=1e-9)
    assert float(info.tau) == pytest.approx(tau, rel=1e-9)
    assert abs(tau) + abs(u) < P.torque_max  # not clipped
    np.testing.assert_allclose(np.asarray(torques), [0.5 * (tau - u), 0.5 * (tau + u)],
                               rtol=1e-9)
    assert float(s1.velocity) == pytest.approx(0.8, rel=1e-9)
    assert float(s1.wheel_speed) == pytest.approx(1.0, rel=1e-9)
    assert float(s1.pitch_rate) == th_dot
    # a large lean saturates both motors at ±torque_max, the yaw split kept in sign
    _, torques, info = lqr_step(s, meas(encoder=(inc, inc), pitch=0.6, pitch_rate=th_dot,
                                        yaw_rate=0.2), ref(1.5, 0.5), p, 0.0)
    assert float(info.tau) > 2 * P.torque_max
    np.testing.assert_array_equal(np.asarray(torques), [P.torque_max, P.torque_max])
    _, torques, info = lqr_step(s, meas(encoder=(inc, inc), pitch=-0.6, pitch_rate=th_dot,
                                        yaw_rate=0.2), ref(1.5, 0.5), p, 0.0)
    np.testing.assert_array_equal(np.asarray(torques), [-P.torque_max, -P.torque_max])


def test_smooth_traction_gate_is_the_odd_relaxation_of_the_ramp():
    """At T > 0 the gate is ``1/2 − soft_clip(x − 1/2, 1/2, T)``, x = (λ̂ − λ*)/w: exactly 1/2 at
    the ramp's middle, symmetric about it (g(λ* + w/2 − d) + g(λ* + w/2 + d) = 1), strictly
    inside (0, 1) at the corners, and within T·ln 2 of the exact ramp (the hinge's gap)."""
    p = P
    mid = p.slip_threshold + 0.5 * p.slip_width
    for temperature in (0.05, 0.2):
        assert float(traction_gate(mid, p, temperature)) == pytest.approx(0.5, abs=1e-15)
        d = jnp.array([0.01, 0.1, 0.3])
        lo, hi = traction_gate(mid - d, p, temperature), traction_gate(mid + d, p, temperature)
        np.testing.assert_allclose(np.asarray(lo + hi), 1.0, atol=1e-12)
        corner = float(traction_gate(p.slip_threshold, p, temperature))
        assert 0.5 < corner < 1.0
        lam = jnp.linspace(0.0, 0.6, 61)
        gap = np.abs(np.asarray(traction_gate(lam, p, temperature))
                     - np.asarray(traction_gate(lam, p, 0.0)))
        assert gap.max() <= temperature * math.log(2) + 1e-12
        assert gap.max() >= 0.5 * temperature * math.log(2)  # it is a relaxation, not the ramp


def test_validated_scalars_are_plain_floats():
    """``validate_lqr`` returns each scalar field as a Python float (the gains as a float64
    array), so a result file's configuration can record the law's parameters as JSON."""
    import json

    ok = validate_lqr(P._replace(slip_threshold=np.float32(0.2), dt=np.asarray(1e-3), torque_max=15))
    for name in ok._fields:
        if name not in ("gains", "yaw_gains"):
            assert type(getattr(ok, name)) is float, name
    assert ok.slip_threshold == pytest.approx(0.2) and ok.torque_max == 15.0
    json.dumps({name: getattr(ok, name) for name in ok._fields if name not in ("gains", "yaw_gains")})
    assert ok.gains.dtype == np.float64 and ok.gains.shape == (4,)


@pytest.mark.parametrize("name", ["encoder_period", "wheel_speed_time_constant", "slip_speed_floor",
                                  "torque_max"])
def test_each_scalar_field_must_be_a_scalar(name):
    with pytest.raises(ValueError, match=f"'{name}': must be a scalar"):
        validate_lqr(P._replace(**{name: np.array([0.01, 0.02])}))
