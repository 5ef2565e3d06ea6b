"""The attitude output's white noise has the configured standard deviation.

``SensorConfig.pitch_noise`` σ_θ is documented as the standard deviation per sample of white
noise on the attitude output, added on top of the true pitch (attitude filter off) or of the
complementary filter's output (filter on), with ``pitch_bias`` as its mean. Over many
independent periods (one PRNG key each) the pitch error must be N(bias, σ_θ²): its mean, its
standard deviation and its Gaussian tail mass are checked. The gyro channel is checked the same
way, for σ_g.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import PlantKinematics, SensorConfig, SensorState, measure

P = paper_robot()
DT = 1e-3
N = 20000  # independent periods
SIGMAS = 5.0  # a mean within 5 standard errors
STD_RTOL = 5.0 / math.sqrt(2 * N)  # sample std of N Gaussian draws: 5 standard errors (2.5 %)
# P(|n| > 2) of a standard normal, and 5 binomial standard errors of its estimate over N draws
TAIL_2SIGMA = math.erfc(2.0 / math.sqrt(2.0))
TAIL_TOL = 5.0 * math.sqrt(TAIL_2SIGMA * (1 - TAIL_2SIGMA) / N)


def kinematics(pitch=0.05, pitch_rate=0.3, yaw_rate=-0.2):
    """A robot leaning forward and turning, at rest on the floor (true values)."""
    z = jnp.zeros(())
    return PlantKinematics(
        x=z, y=z, yaw=z, v=z + 0.5, chassis_acc=z, vertical_acc=z, pitch=z + pitch,
        pitch_rate=z + pitch_rate, pitch_acc=z, yaw_rate=z + yaw_rate, wheel_angle=jnp.zeros(2),
        wheel_rate=jnp.zeros(2), wheel_torque=jnp.zeros(2), airborne=jnp.zeros((), bool),
        imu_acc=jnp.array([P.g * math.sin(pitch), -P.g * math.cos(pitch)]))


@jax.jit
def draws(config, keys):
    """(N,) pitch readings, the filter's output under them, and (N, 2) gyro readings."""
    kin = kinematics()
    state = SensorState(pitch_estimate=kin.pitch + 0.01, gyro_bias=jnp.zeros(2))
    meas, new = jax.vmap(lambda k: measure(kin, P, config, k, state, DT))(keys)
    return meas.pitch, new.pitch_estimate, jnp.stack([meas.pitch_rate, meas.yaw_rate], -1)


def assert_normal(err, mean, std):
    err = np.asarray(err)
    assert abs(err.mean() - mean) < SIGMAS * std / math.sqrt(N), (err.mean(), mean)
    assert abs(err.std() / std - 1.0) < STD_RTOL, (err.std(), std)
    tail = np.mean(np.abs(err - mean) > 2.0 * std)
    assert abs(tail - TAIL_2SIGMA) < TAIL_TOL, tail


def test_pitch_noise_std_without_the_attitude_filter(key):
    """Filter off (τ_a = 0): the reading is θ + b + σ_θ n with n ~ N(0, 1), so θ_meas − θ has
    mean b and standard deviation σ_θ (σ_θ = 0.01 rad, b = 2 mrad), with a Gaussian tail."""
    sigma, bias = 0.01, 0.002
    config = SensorConfig(pitch_noise=sigma, pitch_bias=bias)
    pitch, _, _ = draws(config, jax.random.split(key, N))
    assert_normal(pitch - kinematics().pitch, bias, sigma)


def test_pitch_noise_std_on_top_of_the_attitude_filter(key):
    """Filter on (τ_a = 0.5 s): the white noise is added to the filter's output (an AHRS's own
    output error) and not fed back into it: θ_meas − θ̂_filter ~ N(b, σ_θ²), and the filter's
    own output is the same in every period (noise-free gyro and accelerometer here)."""
    sigma, bias = 0.02, -0.001
    config = SensorConfig(pitch_noise=sigma, pitch_bias=bias, attitude_time_constant=0.5)
    pitch, estimate, _ = draws(config, jax.random.split(key, N))
    assert float(jnp.max(estimate) - jnp.min(estimate)) == 0.0
    assert_normal(pitch - estimate, bias, sigma)


def test_gyro_noise_std(key):
    """Both gyro axes read the true rate plus σ_g n (σ_g = 0.005 rad/s, no bias)."""
    sigma = 0.005
    _, _, gyro = draws(SensorConfig(gyro_noise=sigma), jax.random.split(key, N))
    kin = kinematics()
    assert_normal(gyro[:, 0] - kin.pitch_rate, 0.0, sigma)
    assert_normal(gyro[:, 1] - kin.yaw_rate, 0.0, sigma)
