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
  mounted on the body), quantised to ``counts_per_rev`` (0 = not quantised). The controller adds
  the measured pitch back to get the absolute wheel angle.
* Motor torque (N·m) as the drive estimates it from current × torque constant × gear ratio ×
  efficiency: the applied torque times ``(1 + torque_gain_error)`` plus noise and bias.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from twipjax.dynamics.params import RobotParams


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


class SensorConfig(NamedTuple):
    """Noise (standard deviations), biases, quantisation and delay of each sensor.

    ``*_delay`` are 0/1 flags: 1 delivers the previous period's reading (a one-sample delay).
    """

    accel_noise: Any = 0.0  # m/s²
    accel_bias: Any = 0.0  # m/s², both axes
    gyro_noise: Any = 0.0  # rad/s
    gyro_bias: Any = 0.0  # rad/s
    pitch_noise: Any = 0.0  # rad
    pitch_bias: Any = 0.0  # rad
    counts_per_rev: Any = 0.0  # encoder counts per wheel revolution (0: not quantised)
    torque_noise: Any = 0.0  # N·m
    torque_bias: Any = 0.0  # N·m
    torque_gain_error: Any = 0.0  # relative
    imu_delay: Any = 0.0
    encoder_delay: Any = 0.0
    torque_delay: Any = 0.0


IDEAL_SENSORS = SensorConfig()
"""Perfect, undelayed sensors (the paper's simulation)."""


def realistic_sensors() -> SensorConfig:
    """A realistic set for robustness studies: a MEMS IMU, 2^18-count encoders, a 1-sample delay."""
    return SensorConfig(
        accel_noise=0.05, accel_bias=0.0, gyro_noise=0.002, gyro_bias=0.0, pitch_noise=0.001,
        pitch_bias=0.0, counts_per_rev=2.0**18, torque_noise=0.05, torque_bias=0.0,
        torque_gain_error=0.0, imu_delay=1.0, encoder_delay=1.0, torque_delay=1.0,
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
    step = 2.0 * jnp.pi / c
    q = angle + jax.lax.stop_gradient(jnp.round(angle / step) * step - angle)
    return jnp.where(counts_per_rev > 0, q, angle)


def measure(kin: PlantKinematics, params: RobotParams, config: SensorConfig, key) -> Measurement:
    """Noisy, biased, quantised readings (no delay; see :func:`delay`). ``key``: a PRNG key."""
    ideal = ideal_measurement(kin, params)
    k_acc, k_gyro, k_pitch, k_tau = jax.random.split(key, 4)
    n_acc = jax.random.normal(k_acc, (2,))
    n_gyro = jax.random.normal(k_gyro, (2,))
    n_pitch = jax.random.normal(k_pitch, ())
    n_tau = jax.random.normal(k_tau, (2,))
    return Measurement(
        imu_acc=ideal.imu_acc + config.accel_bias + config.accel_noise * n_acc,
        pitch=ideal.pitch + config.pitch_bias + config.pitch_noise * n_pitch,
        pitch_rate=ideal.pitch_rate + config.gyro_bias + config.gyro_noise * n_gyro[0],
        yaw_rate=ideal.yaw_rate + config.gyro_bias + config.gyro_noise * n_gyro[1],
        encoder=quantize(ideal.encoder, config.counts_per_rev),
        motor_torque=ideal.motor_torque * (1.0 + config.torque_gain_error)
        + config.torque_bias
        + config.torque_noise * n_tau,
    )


def delay(current: Measurement, previous: Measurement, config: SensorConfig) -> Measurement:
    """Apply each sensor's one-sample delay flag: deliver ``previous`` where the flag is 1."""

    def pick(flag, now, before):
        return jnp.where(flag > 0, before, now)

    return Measurement(
        imu_acc=pick(config.imu_delay, current.imu_acc, previous.imu_acc),
        pitch=pick(config.imu_delay, current.pitch, previous.pitch),
        pitch_rate=pick(config.imu_delay, current.pitch_rate, previous.pitch_rate),
        yaw_rate=pick(config.imu_delay, current.yaw_rate, previous.yaw_rate),
        encoder=pick(config.encoder_delay, current.encoder, previous.encoder),
        motor_torque=pick(config.torque_delay, current.motor_torque, previous.motor_torque),
    )
