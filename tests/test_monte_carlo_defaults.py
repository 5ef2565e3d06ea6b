"""The Monte-Carlo study's documented default distributions, as documented and as sampled.

The module docstring of :mod:`twipjax.optimize.monte_carlo` tabulates every ``Distributions``
field's default; the study's results are only reproducible if the code draws from that table.
These tests read the table from the docstring and compare it with ``Distributions()``, then check
the statistics of ``sample_params`` draws against the documented laws: which wheel a one-wheel
ice patch lies under (left or right, equally likely), the uniform initial pitch on ±3°, and the
log-uniform accelerometer noise on [0.01, 1] m/s².
"""

import math
import re

import jax
import numpy as np

from twipjax.optimize import monte_carlo as mc

N = 4000  # draws: one compile of the vmapped sampler
BINOMIAL_SIGMAS = 5.0  # a proportion (or mean) within 5 standard errors of its expectation
# the sample's extremes of a continuous law on [lo, hi] lie within a few (hi − lo)/N of the ends;
# 0.2 % of the width leaves P(miss) = (1 − 0.002)^N ≈ 3e-4 per end
EXTREME_FRACTION = 0.002
UNIFORM_STD_RTOL = 0.035  # sample std of N uniform draws: 5 × its relative standard error 0.7 %
ROUNDING = 1e-12  # relative: the degrees-radians round trip and exp(log(·)) at the ends
NUMBER = r"-?\d+(?:\.\d*)?(?:e-?\d+)?"


def documented_defaults():
    """{field: (numbers,)} from the docstring's table: a row starts with the ``name``, then the
    default up to the next gap of two spaces (a range's unit dropped); a name that ends in ``_``
    continues on the next line (``attitude_time_`` ``constant``); an indented line continues the
    meaning only."""
    lines = mc.__doc__.splitlines()
    rulers = [i for i, line in enumerate(lines) if line.startswith("====")]
    rows = []
    for line in lines[rulers[1] + 1:rulers[2]]:
        m = re.match(r"``(\w+)``(.*)", line)
        if m is None:
            continue
        if rows and rows[-1][0].endswith("_"):
            rows[-1][0] += m.group(1)
        else:
            rows.append([m.group(1), re.split(r"\s{2,}", m.group(2).strip())[0]])
    out = {}
    for name, default in rows:
        text = default.split(")")[0] if default.startswith("(") else default.split()[0]
        out[name] = tuple(float(x) for x in re.findall(NUMBER, text))
    return out


def test_docstring_table_equals_the_distributions_defaults():
    """Every field of ``Distributions`` is in the table, and its documented default (a range
    ``(low, high)`` or a scalar) is the dataclass default exactly."""
    table = documented_defaults()
    defaults = mc.Distributions()._asdict()
    assert set(table) == set(defaults)
    for name, value in defaults.items():
        expected = value if isinstance(value, tuple) else (value,)
        assert table[name] == tuple(float(x) for x in expected), (name, table[name], value)


def test_sampled_lanes_pitch_and_accel_noise_follow_the_documented_laws(key):
    """Over N draws with ``one_wheel_prob = 0.5`` (the full plant's share): half the samples put
    the ice under both wheels, and the rest split evenly between the left (lane 1) and the right
    (lane 2) wheel; the initial pitch is uniform on [−3°, 3°] (never beyond, extremes reached,
    std 3°/√3); the accelerometer noise is log-uniform on [0.01, 1] m/s² (ln uniform: mean
    ln 0.1, std ln(100)/√12). The laws are read from the docstring's table."""
    dist = mc.Distributions(one_wheel_prob=mc.FULL_PLANT_ONE_WHEEL_PROB)
    p = jax.jit(jax.vmap(lambda k: mc.sample_params(k, dist)))(jax.random.split(key, N))
    lane = np.asarray(p.lane)
    assert set(np.unique(lane)) == {0, 1, 2}
    one = lane > 0
    se = math.sqrt(0.25 / N)
    assert abs(one.mean() - 0.5) < BINOMIAL_SIGMAS * se
    left = (lane[one] == 1).mean()  # left vs right among the one-wheel samples
    assert abs(left - 0.5) < BINOMIAL_SIGMAS * math.sqrt(0.25 / one.sum()), left

    pitch = np.degrees(np.asarray(p.initial_pitch))
    documented = documented_defaults()  # the docstring's laws, not the code's defaults
    lo, hi = documented["initial_pitch_deg"]
    assert (lo, hi) == (-3.0, 3.0)
    assert np.all(np.abs(pitch) <= hi * (1 + ROUNDING))  # lo = −hi
    width = hi - lo
    assert pitch.max() > hi - EXTREME_FRACTION * width and pitch.min() < lo + EXTREME_FRACTION * width
    assert abs(pitch.mean()) < BINOMIAL_SIGMAS * (width / math.sqrt(12 * N))
    assert abs(pitch.std() / (width / math.sqrt(12)) - 1.0) < UNIFORM_STD_RTOL

    accel = np.asarray(p.sensor_noise)[:, mc.SENSOR_NOISES.index("accel_noise")]
    lo, hi = documented["accel_noise"]
    assert (lo, hi) == (0.01, 1.0)
    assert np.all(accel >= lo * (1 - ROUNDING)) and np.all(accel <= hi * (1 + ROUNDING))
    log, log_width = np.log(accel), math.log(hi / lo)
    assert log.max() > math.log(hi) - EXTREME_FRACTION * log_width
    assert log.min() < math.log(lo) + EXTREME_FRACTION * log_width
    assert abs(log.mean() - math.log(math.sqrt(lo * hi))) < BINOMIAL_SIGMAS * log_width / math.sqrt(12 * N)
    assert abs(log.std() / (log_width / math.sqrt(12)) - 1.0) < UNIFORM_STD_RTOL
