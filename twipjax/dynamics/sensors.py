"""Sensors of the robot: IMU (eq. 7), gyro, attitude, wheel encoders and motor-torque measurement.

The sensors live with the plant (``dynamics/``) because they are models of physics; the
estimators that invert them live in :mod:`twipjax.control.estimators`.

Plant-side kinematics (:class:`PlantKinematics`) is what every plant model reports after a step;
:func:`ideal_measurement` turns it into what perfect sensors read and :func:`measure` adds
quantisation, noise, bias and a one-sample delay.

Conventions and units
---------------------
* **IMU accelerations follow eq. (7) of the paper**, in the pendulum's frame (x along the body's
  forward axis, z along the body axis pointing up), at distance ``l_IMU`` from the axle::

      a_x = l_IMU θ̈ + g sinθ + V̇ cosθ − z̈ sinθ
      a_z = −l_IMU θ̇² − g cosθ + V̇ sinθ + z̈ cosθ

  which is eq. (7) plus the axle's vertical acceleration z̈ (zero on flat ground; −g in free fall).
  Upright at rest it reads ``a_x = 0``, ``a_z = −g``. This is the rotation into the body frame of
  the IMU point's acceleration *plus* the gravity vector; a physical accelerometer reports the
  specific force (acceleration *minus* gravity), so a real sensor's reading ``f`` maps to this
  convention by ``a_x = f_x + 2 g sinθ``, ``a_z = f_z − 2 g cosθ``.
* Gyro: pitch rate θ̇ (rad/s) and yaw rate ψ̇ (rad/s, counter-clockwise from above), as an AHRS
  reports them; attitude: pitch θ (rad) as an attitude filter reports it.
* Encoders measure each wheel's angle **relative to the pendulum**, ``φ_i − θ`` (the motor is
  mounted on the body), quantised to ``counts_per_rev`` (0 = not quantised) and wrapped into
  ``[0, encoder_period)`` (0 = never wraps). The controller unwraps the increments and adds the
  gyro pitch rate back to get the absolute wheel rate.
* Attitude: the true pitch, or (``attitude_time_constant > 0``) a complementary filter over the
  simulated gyro and accelerometer, as a robot's AHRS computes it; white noise and a bias on top.
  With ``attitude_accel_gate`` G > 0 the filter trusts the accelerometer only while the specific
  force's magnitude is near g (Mahony/Madgwick-style gain scheduling, :func:`accel_trust`): full
  weight while ``| |f| − g | <= G/2``, none beyond G, linear between; in flight (|f| ≈ 0) and at
  a landing spike it integrates the gyro alone. G = 0 is the simple filter.
* Gyro bias: a random walk from ``gyro_bias`` (``gyro_bias_walk``), carried in :class:`SensorState`.
* Motor torque (N·m) as the drive estimates it from current × torque constant × gear ratio ×
  efficiency: the applied torque times ``(1 + torque_gain_error)`` plus noise and bias, quantised
  to ``torque_resolution`` (the current ADC's step).
* Delays: whole periods (0 to :data:`MAX_DELAY`) per sensor group, from a delay line
  (:func:`init_history`, :func:`push_history`, :func:`delay`).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from twipjax.dynamics.params import RobotParams, finite_scalar


class PlantKinematics(NamedTuple):
    """What a plant step reports to the sensors (true values; SI units)."""

    x: Any  # () m, axle position along the track (world X)
    y: Any  # () m, world Y
    yaw: Any  # () rad
    v: Any  # () m/s, chassis velocity V along the heading
    chassis_acc: Any  # () m/s², V̇ (forward, inertial)
    vertical_acc: Any  # () m/s², z̈ of the axle
    pitch: Any  # () rad
    pitch_rate: Any  # () rad/s
    pitch_acc: Any  # () rad/s²
    yaw_rate: Any  # () rad/s
    wheel_angle: Any  # (2,) rad, absolute (left, right)
    wheel_rate: Any  # (2,) rad/s
    wheel_torque: Any  # (2,) N·m, applied (after saturation)
    airborne: Any  # () bool, no normal force
    imu_acc: Any  # (2,) m/s², what the IMU reads in the eq. (7) convention


class Measurement(NamedTuple):
    """What the robot's computer reads each control period."""

    imu_acc: Any  # (2,) m/s², (a_x, a_z) in the eq. (7) convention
    pitch: Any  # () rad, attitude-filter pitch
    pitch_rate: Any  # () rad/s, gyro
    yaw_rate: Any  # () rad/s, gyro
    encoder: Any  # (2,) rad, wheel angle relative to the body (left, right)
    motor_torque: Any  # (2,) N·m, measured (left, right)


MAX_DELAY = 3
"""Largest sensor delay the closed loop carries, in control periods."""


class SensorConfig(NamedTuple):
    """Noise (standard deviations per sample), biases, quantisation, drift and delay of each sensor.

    ``*_delay`` are whole control periods, 0 to :data:`MAX_DELAY` (rounded): the reading of that
    many periods ago is delivered. ``attitude_time_constant`` τ_a > 0 makes the pitch the output of
    a complementary filter over the simulated gyro and accelerometer (:func:`attitude_filter`);
    0 gives the true pitch plus ``pitch_bias`` and white ``pitch_noise``, which are added on top
    of the filter's output too (an AHRS's own output error). ``attitude_accel_gate`` G (m/s²) > 0
    gates the filter's accelerometer correction by the specific force's distance from g
    (:func:`accel_trust`); 0 keeps the simple filter, which trusts the accelerometer always.
    """

    accel_noise: Any = 0.0  # m/s²
    accel_bias: Any = 0.0  # m/s², both axes
    gyro_noise: Any = 0.0  # rad/s
    gyro_bias: Any = 0.0  # rad/s, initial bias of both axes
    pitch_noise: Any = 0.0  # rad, white, on the attitude output
    pitch_bias: Any = 0.0  # rad
    counts_per_rev: Any = 0.0  # encoder counts per wheel revolution (0: not quantised)
    torque_noise: Any = 0.0  # N·m
    torque_bias: Any = 0.0  # N·m
    torque_gain_error: Any = 0.0  # relative
    imu_delay: Any = 0.0  # periods (IMU, gyro and attitude)
    encoder_delay: Any = 0.0  # periods
    torque_delay: Any = 0.0  # periods
    gyro_bias_walk: Any = 0.0  # rad/s/√s: the gyro bias is a random walk from ``gyro_bias``
    attitude_time_constant: Any = 0.0  # s, τ_a of the complementary filter (0: no filter)
    encoder_period: Any = 0.0  # rad: the encoder reading wraps into [0, P) (0: never wraps)
    torque_resolution: Any = 0.0  # N·m, quantum of the current-based torque reading (0: none)
    attitude_accel_gate: Any = 0.0  # m/s², accelerometer gate G of the filter (0: no gate)


class SensorState(NamedTuple):
    """Memory of the sensors between periods (the attitude filter and the drifting gyro bias)."""

    pitch_estimate: Any  # () rad, complementary-filter output
    gyro_bias: Any  # (2,) rad/s, current bias of the (pitch, yaw) gyro axes


IDEAL_SENSORS = SensorConfig()
"""Perfect, undelayed sensors (the paper's simulation)."""

_SIGNED = ("accel_bias", "gyro_bias", "pitch_bias", "torque_bias", "torque_gain_error")
_DELAYS = ("imu_delay", "encoder_delay", "torque_delay")


def validate_sensors(config: SensorConfig) -> SensorConfig:
    """Check a concrete configuration before any jit; raise ``ValueError`` naming the field.

    Every field finite; noise levels, resolutions, periods and time constants >= 0; delays whole
    periods in [0, MAX_DELAY]; ``torque_gain_error`` > −1 (the reading keeps its sign).
    """
    values = {}
    for name in SensorConfig._fields:
        v = finite_scalar(getattr(config, name), f"sensor field {name!r}")
        if name not in _SIGNED and v < 0:
            raise ValueError(f"sensor field {name!r}: must be >= 0, got {v}")
        if name in _DELAYS and (v != int(v) or v > MAX_DELAY):
            raise ValueError(f"sensor field {name!r}: whole periods in [0, {MAX_DELAY}], got {v}")
        values[name] = v
    if values["torque_gain_error"] <= -1:
        raise ValueError("sensor field 'torque_gain_error': must be > -1")
    return SensorConfig(**values)


def realistic_sensors() -> SensorConfig:
    """A MEMS-grade set for a 1 kHz loop, with the sources of each figure.

    * Gyro: white noise 0.005 rad/s per sample (≈ 0.014 °/s/√Hz density over a 500 Hz
      bandwidth, a consumer 6-axis IMU such as BMI088/ICM-42688 class), bias random walk
      1e-4 rad/s/√s (≈ 20 °/h after an hour), no initial bias (the Monte-Carlo draws it).
    * Accelerometer: 0.04 m/s² per sample (≈ 180 µg/√Hz over 500 Hz).
    * Attitude: a complementary filter with τ_a = 0.5 s over that gyro and accelerometer (its
      error is coloured: low-passed chassis acceleration / g plus high-passed gyro drift), no
      extra white noise on top, with the accelerometer gated as robot AHRSs do: full trust while
      | |f| − g | <= 1 m/s² (≈ 0.1 g), none beyond 2 m/s² (``attitude_accel_gate`` = 2). The
      gate never closes on level driving (|f| − g ≈ V̇² / 2g: 0.05 m/s² at V̇ = 1 m/s², 0.2 at
      2 m/s²) and closes in free fall (|f| ≈ 0) and at a landing spike (|f| ≫ g).
    * Encoders: 4096 counts per revolution (a 12-bit magnetic encoder on a hub motor), reading
      relative to the body and wrapping every revolution (an absolute encoder).
    * Motor torque from the phase current: 0.05 N·m noise, 0.01 N·m quantum (a 12-bit current ADC
      over ±20 A with K_t·gear ≈ 0.75 N·m/A, at the wheel).
    * Every reading arrives one period late.
    """
    return SensorConfig(
        accel_noise=0.04, accel_bias=0.0, gyro_noise=0.005, gyro_bias=0.0, pitch_noise=0.0,
        pitch_bias=0.0, counts_per_rev=4096.0, torque_noise=0.05, torque_bias=0.0,
        torque_gain_error=0.0, imu_delay=1.0, encoder_delay=1.0, torque_delay=1.0,
        gyro_bias_walk=1e-4, attitude_time_constant=0.5, encoder_period=2.0 * math.pi,
        torque_resolution=0.01, attitude_accel_gate=2.0,
    )


def imu_acceleration(pitch, pitch_rate, pitch_acc, chassis_acc, vertical_acc, l_imu, g):
    """(2,) IMU accelerations ``(a_x, a_z)``, eq. (7) with the axle's vertical acceleration."""
    s, c = jnp.sin(pitch), jnp.cos(pitch)
    a_x = l_imu * pitch_acc + g * s + chassis_acc * c - vertical_acc * s
    a_z = -l_imu * pitch_rate**2 - g * c + chassis_acc * s + vertical_acc * c
    return jnp.stack([a_x, a_z])


def eq7_from_specific_force(specific_force, pitch, g):
    """(2,) eq.-(7) reading from a physical accelerometer's specific force ``(f_x, f_z)``.

    A physical accelerometer reports acceleration minus gravity (+g up at rest); eq. (7) adds
    gravity instead: ``a_x = f_x + 2 g sinθ``, ``a_z = f_z − 2 g cosθ``.
    """
    return jnp.stack([specific_force[0] + 2.0 * g * jnp.sin(pitch),
                      specific_force[1] - 2.0 * g * jnp.cos(pitch)])


def ideal_measurement(kin: PlantKinematics, params: RobotParams) -> Measurement:
    """Readings of perfect sensors."""
    return Measurement(
        imu_acc=kin.imu_acc,
        pitch=kin.pitch,
        pitch_rate=kin.pitch_rate,
        yaw_rate=kin.yaw_rate,
        encoder=kin.wheel_angle - kin.pitch,
        motor_torque=kin.wheel_torque,
    )


def quantize(angle, counts_per_rev):
    """Encoder quantisation (rad) with a straight-through gradient; ``counts_per_rev = 0``: none."""
    c = jnp.where(counts_per_rev > 0, counts_per_rev, 1.0)
    return quantize_to(angle, jnp.where(counts_per_rev > 0, 2.0 * jnp.pi / c, 0.0))


def init_sensor_state(kin: PlantKinematics, config: SensorConfig) -> SensorState:
    """Sensor memory at the start: the attitude filter converged on the true pitch."""
    return SensorState(pitch_estimate=kin.pitch + jnp.zeros(()),
                       gyro_bias=config.gyro_bias + jnp.zeros(2))


def accelerometer_pitch(specific_force):
    """Tilt from a physical accelerometer alone, ``atan2(−f_x, f_z)`` (rad, forward lean +).

    ``specific_force`` (f_x, f_z), m/s², is what a real accelerometer reports (acceleration minus
    gravity: ``f_z = +g`` upright at rest; :func:`specific_force_from_eq7`). Exact at rest
    (``f_x = −g sinθ``, ``f_z = g cosθ``); chassis acceleration V̇ and θ̈ bias it by about
    ``−(V̇ + l_IMU θ̈) / g`` (accelerating forward reads as leaning back). Computed with arithmetic
    and square roots only (two half-angle steps to ``u = tan(θ/4)``, then the arctan series to
    u¹⁵: error below 1e-11 rad for |θ| <= 50°, below 1e-7 rad up to 90°), because XLA's CPU
    arctan and atan2 do not give the same bits in every batch layout, and the Monte-Carlo's
    chunk-size invariance relies on that. In free fall the reading is (0, 0) and the tilt
    undefined: it reads 0 (bounded).
    """
    x, y = specific_force[1], -specific_force[0]
    den = jnp.sqrt(x * x + y * y) + x
    ok = den > 1e-6
    half = jnp.where(ok, y / jnp.where(ok, den, 1.0), 0.0)  # tan(θ/2)
    u = half / (1.0 + jnp.sqrt(1.0 + half * half))  # tan(θ/4)
    u2 = u * u
    series = 0.0
    for n in range(7, -1, -1):  # Σ (−1)^n u^(2n+1) / (2n+1), Horner in u²
        series = (-1.0) ** n / (2 * n + 1) + u2 * series
    return 4.0 * u * series


def specific_force_from_eq7(imu_acc, pitch, g):
    """(2,) a physical accelerometer's specific force from an eq.-(7) reading at pitch θ.

    The inverse of :func:`eq7_from_specific_force`: ``f_x = a_x − 2 g sinθ``,
    ``f_z = a_z + 2 g cosθ``. The sensor model applies it with the true pitch (the accelerometer
    physically measures f); the attitude filter sees f, as a robot's AHRS does.
    """
    return jnp.stack([imu_acc[0] - 2.0 * g * jnp.sin(pitch), imu_acc[1] + 2.0 * g * jnp.cos(pitch)])


def accel_trust(specific_force, gate, g):
    """Weight in [0, 1] of the accelerometer's tilt in the attitude filter (``gate`` G, m/s²).

    ``d = | |f| − g |`` is how far the specific force's magnitude is from gravity's: the tilt
    ``atan2(−f_x, f_z)`` is only a tilt while the body is not accelerating, i.e. ``|f| ≈ g``. The
    weight is 1 for ``d <= G/2``, 0 for ``d >= G`` and linear between (a Mahony/Madgwick-style
    gain that falls to 0); ``G = 0`` gives 1 always (the simple filter). No gradient flows
    through the gate's switching (it is piecewise linear, like the clamp it is).
    """
    safe = jnp.where(gate > 0, gate, 1.0)
    squared = specific_force[0] ** 2 + specific_force[1] ** 2
    deviation = jnp.abs(jnp.sqrt(jnp.maximum(squared, 1e-30)) - g)  # finite gradient at f = 0
    trust = jnp.clip(2.0 - 2.0 * deviation / safe, 0.0, 1.0)
    return jnp.where(gate > 0, trust, 1.0)


def attitude_filter(previous, gyro_pitch_rate, specific_force, time_constant, dt, trust=1.0):
    """One step of the complementary filter ``θ̂_k = γ (θ̂_{k−1} + θ̇_gyro dt) + (1 − γ) θ_acc``.

    ``γ = τ_a / (τ_a + dt)``; ``θ_acc`` from :func:`accelerometer_pitch` of the specific force.
    ``trust`` w ∈ [0, 1] (:func:`accel_trust`) scales the accelerometer's gain: the filter uses
    ``γ_w = 1 − (1 − γ) w``, so w = 0 integrates the gyro alone and w = 1 is the filter above
    (bit for bit).
    Error statistics (documented, tested) for small angles with white
    gyro noise σ_g, white accelerometer noise σ_a on a_x and a constant gyro bias b: the error is
    an AR(1) process with lag-one correlation γ, stationary variance
    ``(γ² dt² σ_g² + (1 − γ)² σ_a² / g²) / (1 − γ²)`` and mean ``b τ_a`` (the bias integrated over
    the filter's memory).
    """
    gamma = time_constant / (time_constant + dt)
    gamma = jnp.where(trust >= 1.0, gamma, 1.0 - (1.0 - gamma) * trust)
    return gamma * (previous + gyro_pitch_rate * dt) + (1.0 - gamma) * accelerometer_pitch(
        specific_force)


def wrap_angle(angle, period):
    """``angle`` wrapped into [0, P) (an absolute encoder, or a counter that overflows); P = 0: as is.

    Straight-through gradient (the wrap is piecewise constant).
    """
    safe = jnp.where(period > 0, period, 1.0)
    wrapped = angle + jax.lax.stop_gradient(-safe * jnp.floor(angle / safe))
    return jnp.where(period > 0, wrapped, angle)


def quantize_to(value, resolution):
    """``value`` rounded to a multiple of ``resolution`` (0: none), straight-through gradient."""
    safe = jnp.where(resolution > 0, resolution, 1.0)
    q = value + jax.lax.stop_gradient(jnp.round(value / safe) * safe - value)
    return jnp.where(resolution > 0, q, value)


def measure(kin: PlantKinematics, params: RobotParams, config: SensorConfig, key,
            state: SensorState, dt) -> tuple[Measurement, SensorState]:
    """Noisy, biased, quantised readings and the new sensor memory (delays: :func:`delay`).

    ``key``: a PRNG key for this period; ``state``: from :func:`init_sensor_state` or the last
    call; ``dt`` (s): the period. The gyro bias walks by ``gyro_bias_walk · √dt`` per period; the
    pitch is the complementary filter's output when ``attitude_time_constant > 0``.
    """
    ideal = ideal_measurement(kin, params)
    k_acc, k_gyro, k_pitch, k_tau, k_walk = jax.random.split(key, 5)
    n_acc = jax.random.normal(k_acc, (2,))
    n_gyro = jax.random.normal(k_gyro, (2,))
    n_pitch = jax.random.normal(k_pitch, ())
    n_tau = jax.random.normal(k_tau, (2,))
    bias = state.gyro_bias + config.gyro_bias_walk * jnp.sqrt(dt) * jax.random.normal(k_walk, (2,))
    gyro = jnp.stack([ideal.pitch_rate, ideal.yaw_rate]) + bias + config.gyro_noise * n_gyro
    imu_acc = ideal.imu_acc + config.accel_bias + config.accel_noise * n_acc
    filtered = config.attitude_time_constant > 0
    tau_a = jnp.where(filtered, config.attitude_time_constant, 1.0)
    force = specific_force_from_eq7(imu_acc, kin.pitch, params.g)  # what the accelerometer senses
    trust = accel_trust(force, config.attitude_accel_gate, params.g)
    estimate = jnp.where(filtered, attitude_filter(state.pitch_estimate, gyro[0], force, tau_a, dt,
                                                   trust), ideal.pitch)
    torque = (ideal.motor_torque * (1.0 + config.torque_gain_error) + config.torque_bias
              + config.torque_noise * n_tau)
    meas = Measurement(
        imu_acc=imu_acc,
        pitch=estimate + config.pitch_bias + config.pitch_noise * n_pitch,
        pitch_rate=gyro[0],
        yaw_rate=gyro[1],
        encoder=wrap_angle(quantize(ideal.encoder, config.counts_per_rev), config.encoder_period),
        motor_torque=quantize_to(torque, config.torque_resolution),
    )
    return meas, SensorState(pitch_estimate=estimate, gyro_bias=bias)


def init_history(measurement: Measurement) -> Measurement:
    """The delay line: each field with a leading axis of ``MAX_DELAY + 1`` copies (newest first)."""
    return jax.tree.map(lambda x: jnp.stack([x] * (MAX_DELAY + 1)), measurement)


def push_history(history: Measurement, measurement: Measurement) -> Measurement:
    """Shift the delay line by one period and put ``measurement`` in front."""
    return jax.tree.map(lambda h, x: jnp.concatenate([x[None], h[:-1]]), history, measurement)


def delay(history: Measurement, config: SensorConfig) -> Measurement:
    """The delivered readings: each sensor's entry ``*_delay`` periods back in ``history``."""

    def pick(periods, h):
        i = jnp.clip(jnp.round(periods), 0, MAX_DELAY).astype(jnp.int32)
        return jax.lax.dynamic_index_in_dim(h, i, keepdims=False)

    return Measurement(
        imu_acc=pick(config.imu_delay, history.imu_acc),
        pitch=pick(config.imu_delay, history.pitch),
        pitch_rate=pick(config.imu_delay, history.pitch_rate),
        yaw_rate=pick(config.imu_delay, history.yaw_rate),
        encoder=pick(config.encoder_delay, history.encoder),
        motor_torque=pick(config.torque_delay, history.motor_torque),
    )
