"""Sensor tolerance: survival against the level of one sensor imperfection at a time.

Each *channel* sets one imperfection on otherwise perfect sensors (:data:`CHANNELS`); every
other part of an example (the ice's position, the ±10 % robot, the initial pitch) is sampled by
:mod:`twipjax.optimize.monte_carlo` from the paper's ice distributions (:func:`paper_ice`). The
*cliff* of a controller in a channel is the level at which its survival first drops below 0.5
(:func:`cliff`). No I/O here; ``experiments/sensor_tolerance.py`` owns the loops and files.

Units: pitch noise and bias rad, gyro noise and bias rad/s, accelerometer m/s², torque N·m,
encoder counts per revolution, delay control periods, attitude-filter time constant s.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from twipjax.dynamics.sensors import IDEAL_SENSORS, SensorConfig, validate_sensors
from twipjax.optimize import monte_carlo as mc


class Channel(NamedTuple):
    """One sensor imperfection: the :class:`SensorConfig` fields it sets and the levels to try."""

    fields: tuple  # SensorConfig fields set to the level (delay: all three groups)
    levels: tuple  # in increasing severity (encoders: decreasing counts)
    unit: str
    worse_when: str  # "higher" or "lower" (encoder counts)


CHANNELS = {
    "pitch_noise": Channel(("pitch_noise",), (0.0, 0.5e-3, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2),
                           "rad", "higher"),
    "gyro_noise": Channel(("gyro_noise",), (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5), "rad/s",
                          "higher"),
    "gyro_bias": Channel(("gyro_bias",), (0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2), "rad/s",
                         "higher"),
    "accel_noise": Channel(("accel_noise",), (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0), "m/s²",
                           "higher"),
    "accel_bias": Channel(("accel_bias",), (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0), "m/s²", "higher"),
    "encoder_cpr": Channel(("counts_per_rev",), (2.0**18, 2.0**16, 2.0**14, 2.0**13, 2.0**12,
                                                 2.0**11, 2.0**10, 2.0**9), "counts/rev", "lower"),
    "torque_noise": Channel(("torque_noise",), (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0), "N·m",
                            "higher"),
    "delay": Channel(("imu_delay", "encoder_delay", "torque_delay"), (0.0, 1.0, 2.0, 3.0),
                     "periods", "higher"),
    "attitude_filter": Channel(("attitude_time_constant",), (0.0, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
                               "s (0: true pitch)", "higher"),
}
"""The channels of the study. ``attitude_filter`` is not an error level but the complementary
filter's time constant: it shows how the attitude estimator itself changes the outcome."""

QUICK_LEVELS = {"pitch_noise": (0.0, 5e-3), "encoder_cpr": (2.0**18, 2.0**10), "delay": (0.0, 3.0)}
"""A small subset for ``--quick`` (smoke tests)."""

TARGET = {"pitch_noise": 5e-3, "gyro_noise": 0.02, "counts_per_rev": 1024.0}
"""The robot-ready target: the proposed controller survives >= 0.9 with these together."""


def channel_sensors(channel: str, level: float, base: SensorConfig = IDEAL_SENSORS) -> SensorConfig:
    """``base`` with one channel at ``level``; raises ``ValueError`` for an unknown channel."""
    if channel not in CHANNELS:
        raise ValueError(f"unknown sensor channel {channel!r}; expected one of {sorted(CHANNELS)}")
    level = float(level)
    if not math.isfinite(level) or level < 0:
        raise ValueError(f"channel {channel!r}: level must be finite and >= 0, got {level}")
    return validate_sensors(base._replace(**{f: level for f in CHANNELS[channel].fields}))


def paper_ice(scenario: str) -> mc.Distributions:
    """The paper's ice (μ_s 0.2, μ_k 0.1) at a random position around the paper's layout.

    ``acceleration``: the patch starts at U(0.5, 1.5) m and is U(3, 5) m long (paper: 1–4 m);
    ``deceleration``: U(0.5, 1.5) m, U(4, 6) m long (paper: 1.5–6 m). The robot is ±10 % and
    the initial pitch ±3° (the Monte-Carlo defaults); the sensors come from the channel.
    """
    lengths = {"acceleration": [3.0, 5.0], "deceleration": [4.0, 6.0]}
    if scenario not in lengths:
        raise ValueError(f"unknown ice profile {scenario!r}; expected one of {sorted(lengths)}")
    return mc.distributions_from_dict({"ice_mu_s": [0.2, 0.2], "ice_mu_k_ratio": [0.5, 0.5],
                                       "patch_start": [0.5, 1.5], "patch_length": lengths[scenario]})


def cliff(levels, survival, worse_when: str = "higher", threshold: float = 0.5):
    """The first level (in order of severity) at which ``survival`` drops below ``threshold``.

    Returns ``(level, interpolated)``: the first failing level and the crossing interpolated
    linearly between it and the previous level (in log scale for encoder counts); ``(None,
    None)`` if survival never drops below ``threshold``; ``(levels[0], levels[0])`` if the
    mildest level already fails.
    """
    levels = np.asarray(levels, float)
    survival = np.asarray(survival, float)
    below = np.flatnonzero(survival < threshold)
    if below.size == 0:
        return None, None
    i = int(below[0])
    if i == 0:
        return float(levels[0]), float(levels[0])
    s0, s1 = survival[i - 1], survival[i]
    w = (s0 - threshold) / (s0 - s1)
    if worse_when == "lower":
        lo, hi = math.log(levels[i - 1]), math.log(levels[i])
        return float(levels[i]), float(math.exp(lo + w * (hi - lo)))
    return float(levels[i]), float(levels[i - 1] + w * (levels[i] - levels[i - 1]))
