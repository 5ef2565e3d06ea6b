"""Batched Monte-Carlo robustness studies: sampled surfaces, references, robots and sensors.

Every sample ``i`` is drawn from ``fold_in(PRNGKey(seed), i)`` alone, so a sample's parameters and
outcome do not depend on the chunk size, the batch size or the number of devices. ``run_chunk`` is
a pure function of an index array (the caller applies ``jit`` and shards the indices);
:func:`wilson_interval` and :func:`summarize` turn outcomes into statistics. No I/O here.

Distributions (``Distributions``; every range is ``(low, high)``, sampled uniformly unless noted):

====================  =====================  ==============================================
field                 default                meaning
====================  =====================  ==============================================
``ice_mu_s``          (0.05, 0.40)           static coefficient of the ice patch
``ice_mu_k_ratio``    (0.30, 1.00)           μ_k / μ_s of the ice (so μ_k <= μ_s always)
``patch_start``       (0.5, 3.0) m           X where the ice starts
``patch_length``      (1.0, 5.0) m           its length
``one_wheel_prob``    0.0                    probability that the ice lies under one wheel only
                                             (left or right, equally likely; full plant only)
``v_start``           (0.0, 1.5) m/s         initial speed and first V_ref (scenario
                                             ``random``; the named scenarios use the paper's)
``v_step``            (-1.5, 1.5) m/s        change of V_ref at ``t_step`` (clipped at >= 0)
``t_step``            (2.0, 4.0) s           time of the reference step
``mass_rel``          0.10                   m_B, m_W each scaled by U(1 − x, 1 + x)
``inertia_rel``       0.10                   I_2, I_1, I_3, J_W each scaled by U(1 − x, 1 + x)
``l_rel``             0.10                   l scaled by U(1 − x, 1 + x)
``noise_scale``       (1.0, 1.0)             × every sampled noise level (0: noiseless)
``bias_scale``        (1.0, 1.0)             × every sampled bias level (0: unbiased)
``initial_pitch_deg`` (-3.0, 3.0) deg        initial pitch
``pitch_noise``       (1e-4, 0.09) rad       white noise on the attitude output, log-uniform
``gyro_noise``        (1e-3, 0.36) rad/s     gyro white noise (both axes), log-uniform
``accel_noise``       (0.01, 1.0) m/s²       accelerometer white noise, log-uniform
``torque_noise``      (0.01, 1.0) N·m        measured-torque noise, log-uniform
``pitch_bias``        (1e-4, 0.02) rad       attitude bias, log-uniform, random sign
``gyro_bias``         (1e-4, 0.05) rad/s     initial gyro bias, log-uniform, random sign
``accel_bias``        (1e-3, 0.2) m/s²       accelerometer bias, log-uniform, random sign
``torque_bias``       (1e-3, 0.2) N·m        measured-torque bias, log-uniform, random sign
``encoder_cpr``       (1024, 262144)         encoder counts per revolution, log-uniform,
                                             whole counts ([0, 0]: not quantised)
``sensor_delay``      (0, 3) periods         every sensor's delay, uniform over the integers
``attitude_time_``    (0.2, 2.0) s           complementary-filter time constant (0: the
``constant``                                 true pitch plus noise)
====================  =====================  ==============================================

The sensors are ``realistic_sensors()`` (gyro bias random walk, 2π-wrapping encoders, torque
quantisation) with the levels above and the attitude filter ungated (``attitude_accel_gate`` 0:
the simple complementary filter, the harder case). The ranges reach at least twice past every
controller's cliff measured by ``experiments/sensor_tolerance.py`` (the level where its survival
on the paper's ice drops below 0.5: conventional MTTE at 43.7 mrad pitch noise, 0.160 rad/s gyro
noise and 29 900 counts per revolution; the proposed law showed none within the tested levels);
noise levels are log-uniform, so half the draws lie below the geometric mean of each range. The
controller keeps
the *nominal* robot as its model while the plant is perturbed (model mismatch).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twipjax import sim
from twipjax.control.controller import Reference
from twipjax.dynamics import full, longitudinal
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import MAX_DELAY, SensorConfig, realistic_sensors
from twipjax.jsonio import finite_float
from twipjax.scenarios import ACROSS, PROFILES, one_patch_surface

PLANTS = ("longitudinal", "full", "mjx")
FULL_PLANT_ONE_WHEEL_PROB = 0.5
"""The studies' share of samples with the ice under one wheel on the full plant (``--plant full``
in ``monte_carlo.py`` and ``tune.py``), unless ``one_wheel_prob`` is set."""
FULL_PLANT_YAW_RATE_REF = (-1.0, 1.0)
"""rad/s: the uniform range of the yaw-rate reference step (from each sample's t_step on) of the
tuning runs on the full plant (``tune.py --plant full``, the tuning benchmark, the gradient
diagnostic)."""
SCENARIOS = ("random", "acceleration", "deceleration", "solo_wheel")


class Distributions(NamedTuple):
    """The Monte-Carlo study's sampling distributions: the table in the module docstring gives
    every field's meaning, default and units (each range ``(low, high)``, uniform unless noted
    log-uniform; the ``*_rel`` fields the half-widths x of the U(1 − x, 1 + x) robot scales)."""

    ice_mu_s: tuple = (0.05, 0.40)
    ice_mu_k_ratio: tuple = (0.30, 1.00)
    patch_start: tuple = (0.5, 3.0)
    patch_length: tuple = (1.0, 5.0)
    one_wheel_prob: float = 0.0
    v_start: tuple = (0.0, 1.5)
    v_step: tuple = (-1.5, 1.5)
    t_step: tuple = (2.0, 4.0)
    mass_rel: float = 0.10
    inertia_rel: float = 0.10
    l_rel: float = 0.10
    noise_scale: tuple = (1.0, 1.0)
    bias_scale: tuple = (1.0, 1.0)
    initial_pitch_deg: tuple = (-3.0, 3.0)
    pitch_noise: tuple = (1e-4, 0.09)
    gyro_noise: tuple = (1e-3, 0.36)
    accel_noise: tuple = (0.01, 1.0)
    torque_noise: tuple = (0.01, 1.0)
    pitch_bias: tuple = (1e-4, 0.02)
    gyro_bias: tuple = (1e-4, 0.05)
    accel_bias: tuple = (1e-3, 0.2)
    torque_bias: tuple = (1e-3, 0.2)
    encoder_cpr: tuple = (1024.0, 262144.0)
    sensor_delay: tuple = (0.0, 3.0)
    attitude_time_constant: tuple = (0.2, 2.0)


SENSOR_NOISES = ("pitch_noise", "gyro_noise", "accel_noise", "torque_noise")
SENSOR_BIASES = ("pitch_bias", "gyro_bias", "accel_bias", "torque_bias")
_RANGES = ("ice_mu_s", "ice_mu_k_ratio", "patch_start", "patch_length", "v_start", "v_step",
           "t_step", "noise_scale", "bias_scale", "initial_pitch_deg", "encoder_cpr",
           "sensor_delay", "attitude_time_constant") + SENSOR_NOISES + SENSOR_BIASES
_SCALARS = ("one_wheel_prob", "mass_rel", "inertia_rel", "l_rel")
PLAUSIBLE_BOUNDS = {
    # field -> the closed interval every value of it must lie in (units as in the table above)
    "ice_mu_s": (0.0, 3.0), "ice_mu_k_ratio": (0.0, 1.0), "patch_start": (-1e3, 1e3),
    "patch_length": (0.0, 1e4), "one_wheel_prob": (0.0, 1.0), "v_start": (0.0, 20.0),
    "v_step": (-20.0, 20.0), "t_step": (0.0, 1e4), "mass_rel": (0.0, 0.99),
    "inertia_rel": (0.0, 0.99), "l_rel": (0.0, 0.99), "noise_scale": (0.0, 1e3),
    "bias_scale": (0.0, 1e3), "initial_pitch_deg": (-90.0, 90.0), "pitch_noise": (0.0, 1.0),
    "gyro_noise": (0.0, 10.0), "accel_noise": (0.0, 100.0), "torque_noise": (0.0, 100.0),
    "pitch_bias": (0.0, 1.0), "gyro_bias": (0.0, 10.0), "accel_bias": (0.0, 100.0),
    "torque_bias": (0.0, 100.0), "encoder_cpr": (0.0, 2.0**31), "sensor_delay": (0.0, MAX_DELAY),
    "attitude_time_constant": (0.0, 100.0),
}
"""The plausible interval of every distribution field; a value outside is refused by name."""


def distributions_from_dict(overrides: dict, base: Distributions | None = None) -> Distributions:
    """Validated distributions: ``base`` (the defaults) with ``overrides`` applied.

    Raises ``ValueError`` (and nothing else) naming the field for an unknown field, a malformed
    range, a non-numeric or non-finite value, a value outside :data:`PLAUSIBLE_BOUNDS`, μ < 0,
    μ_k > μ_s (a ratio above 1), a probability outside [0, 1], a relative spread outside [0, 1),
    or a negative patch length.
    """
    base = Distributions() if base is None else base
    if not isinstance(overrides, dict):
        raise ValueError(f"distributions: expected an object of fields, got {type(overrides).__name__}")
    unknown = sorted(str(k) for k in set(overrides) - set(Distributions._fields))
    if unknown:
        raise ValueError(f"distribution field {unknown[0][:40]!r}: unknown field "
                         f"(known: {', '.join(Distributions._fields)})")

    def number(name, raw):
        try:
            return finite_float(raw, name)
        except ValueError as e:  # "field 'name': ..." -> "distribution field 'name': ..."
            raise ValueError(f"distribution {e}") from None

    values = base._asdict()
    for name, raw in overrides.items():
        if name in _RANGES:
            if not isinstance(raw, (list, tuple)) or len(raw) != 2:
                raise ValueError(f"distribution field {name!r}: expected [low, high], got "
                                 f"{str(raw)[:40]}")
            values[name] = (number(name, raw[0]), number(name, raw[1]))
        else:
            values[name] = number(name, raw)
    d = Distributions(**values)
    for name in _RANGES:
        lo, hi = getattr(d, name)
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ValueError(f"distribution field {name!r}: need finite low <= high, got {lo}, {hi}")
    for name in _SCALARS:
        if not math.isfinite(getattr(d, name)):
            raise ValueError(f"distribution field {name!r}: must be finite")
    if d.ice_mu_s[0] < 0:
        raise ValueError(f"distribution field 'ice_mu_s': μ must be >= 0, got {d.ice_mu_s}")
    if d.ice_mu_k_ratio[0] < 0:
        raise ValueError("distribution field 'ice_mu_k_ratio': μ_k must be >= 0")
    if d.ice_mu_k_ratio[1] > 1:
        raise ValueError("distribution field 'ice_mu_k_ratio': μ_k / μ_s above 1 would give "
                         f"μ_k > μ_s, got {d.ice_mu_k_ratio}")
    if d.patch_length[0] <= 0:
        raise ValueError("distribution field 'patch_length': must be > 0")
    if not 0 <= d.one_wheel_prob <= 1:
        raise ValueError("distribution field 'one_wheel_prob': a probability in [0, 1]")
    for name in ("mass_rel", "inertia_rel", "l_rel"):
        if not 0 <= getattr(d, name) < 1:
            raise ValueError(f"distribution field {name!r}: a relative spread in [0, 1)")
    if d.v_start[0] < 0:
        raise ValueError("distribution field 'v_start': speeds must be >= 0")
    for name in ("noise_scale", "bias_scale", "attitude_time_constant"):
        if getattr(d, name)[0] < 0:
            raise ValueError(f"distribution field {name!r}: levels must be >= 0, got "
                             f"{getattr(d, name)}")
    for name in SENSOR_NOISES + SENSOR_BIASES:
        lo, hi = getattr(d, name)
        if not (lo > 0 or lo == hi == 0):
            raise ValueError(f"distribution field {name!r}: a log-uniform range needs "
                             f"0 < low <= high (or [0, 0]: off), got {getattr(d, name)}")
    cpr = d.encoder_cpr
    if not (cpr == (0.0, 0.0) or cpr[0] >= 1):
        raise ValueError("distribution field 'encoder_cpr': counts per revolution >= 1 "
                         f"(or [0, 0]: not quantised), got {cpr}")
    if not (0 <= d.sensor_delay[0] and d.sensor_delay[1] <= MAX_DELAY):
        raise ValueError(f"distribution field 'sensor_delay': periods in [0, {MAX_DELAY}], got "
                         f"{d.sensor_delay}")
    for name, (low, high) in PLAUSIBLE_BOUNDS.items():  # after the physics checks above
        value = getattr(d, name)
        for v in (value if isinstance(value, tuple) else (value,)):
            if not low <= v <= high:
                raise ValueError(f"distribution field {name!r}: every value must lie in "
                                 f"[{low:g}, {high:g}], got {v:g}")
    return d


class SampleParams(NamedTuple):
    """What was sampled for one example (all scalars)."""

    ice_mu_s: Any
    ice_mu_k: Any
    patch_start: Any
    patch_length: Any
    lane: Any  # 0 both wheels, 1 left only, 2 right only
    v_initial: Any  # m/s, initial speed
    v_start: Any  # m/s, V_ref before the step
    v_end: Any  # m/s, V_ref after the step
    t_step: Any
    mass_scale: Any
    inertia_scale: Any
    l_scale: Any
    noise_scale: Any
    bias_scale: Any
    initial_pitch: Any  # rad
    sensor_noise: Any  # (4,) pitch (rad), gyro (rad/s), accel (m/s²), torque (N·m), × noise_scale
    sensor_bias: Any  # (4,) the same channels' biases, signed, × bias_scale
    encoder_cpr: Any  # counts per revolution (0: not quantised)
    sensor_delay: Any  # periods, every sensor
    attitude_time_constant: Any  # s, complementary filter (0: true pitch)


def _uniform(key, bounds):
    return jax.random.uniform(key, (), minval=bounds[0], maxval=bounds[1])


def _log_uniform_each(key, bounds):
    """(len(bounds),) independent log-uniform draws on each [low, high]; (0, 0) gives 0."""
    lo = jnp.array([math.log(max(b[0], 1e-300)) for b in bounds])
    hi = jnp.array([math.log(max(b[1], 1e-300)) for b in bounds])
    on = jnp.array([b[1] > 0 for b in bounds])
    return jnp.where(on, jnp.exp(jax.random.uniform(key, (len(bounds),), minval=lo, maxval=hi)), 0.0)


def _log_uniform(key, bounds):
    """Log-uniform on [low, high], rounded to a whole count; (0, 0) gives 0 (not quantised)."""
    return jnp.round(_log_uniform_each(key, [bounds])[0])


def sample_params(key, dist: Distributions, scenario: str = "random") -> SampleParams:
    """Draw one example's parameters from its own key (see the module docstring)."""
    k = jax.random.split(key, 21)
    mu_s = _uniform(k[0], dist.ice_mu_s)
    lane = jnp.where(jax.random.uniform(k[4]) < dist.one_wheel_prob,
                     1 + (jax.random.uniform(k[5]) < 0.5).astype(jnp.int32), 0)
    v0 = _uniform(k[6], dist.v_start)
    v1 = jnp.maximum(v0 + _uniform(k[7], dist.v_step), 0.0)
    t_step = _uniform(k[8], dist.t_step)
    v_init = v0
    if scenario != "random":  # the paper's profile and ice lane (scenarios.PROFILES)
        profile = PROFILES[scenario]
        v_init, v0, v1, t_step = (jnp.full((), x, v0.dtype) for x in (
            profile.v_initial, profile.v_before, profile.v_after, profile.t_step))
        lane = jnp.full((), 1 if profile.ice_lane == "left" else 0, jnp.int32)
    return SampleParams(
        ice_mu_s=mu_s,
        ice_mu_k=mu_s * _uniform(k[1], dist.ice_mu_k_ratio),
        patch_start=_uniform(k[2], dist.patch_start),
        patch_length=_uniform(k[3], dist.patch_length),
        lane=lane,
        v_initial=v_init,
        v_start=v0,
        v_end=v1,
        t_step=t_step,
        mass_scale=_uniform(k[9], (1 - dist.mass_rel, 1 + dist.mass_rel)),
        inertia_scale=_uniform(k[10], (1 - dist.inertia_rel, 1 + dist.inertia_rel)),
        l_scale=_uniform(k[11], (1 - dist.l_rel, 1 + dist.l_rel)),
        noise_scale=_uniform(k[12], dist.noise_scale),
        bias_scale=_uniform(k[13], dist.bias_scale),
        initial_pitch=jnp.radians(_uniform(k[14], dist.initial_pitch_deg)),
        sensor_noise=_log_uniform_each(k[15], [getattr(dist, n) for n in SENSOR_NOISES]),
        sensor_bias=_log_uniform_each(k[16], [getattr(dist, n) for n in SENSOR_BIASES])
        * jnp.where(jax.random.uniform(k[17], (4,)) < 0.5, -1.0, 1.0),
        encoder_cpr=_log_uniform(k[18], dist.encoder_cpr),
        sensor_delay=jnp.minimum(jnp.floor(_uniform(k[19], (dist.sensor_delay[0],
                                                             dist.sensor_delay[1] + 1.0))),
                                 dist.sensor_delay[1]),
        attitude_time_constant=_uniform(k[20], dist.attitude_time_constant),
    )


def sample_sensors(p: SampleParams) -> SensorConfig:
    """The sensors of one example: ``realistic_sensors()`` with the sampled channel levels (every
    draw, signs included, lives in ``p``), and the attitude filter *ungated*
    (``attitude_accel_gate = 0``): the study stresses the simple complementary filter, which
    trusts the accelerometer in flight and at landings too, the harder case for every
    controller."""
    base = realistic_sensors()
    noise = p.noise_scale * p.sensor_noise
    bias = p.bias_scale * p.sensor_bias
    return base._replace(
        pitch_noise=noise[0], gyro_noise=noise[1], accel_noise=noise[2], torque_noise=noise[3],
        pitch_bias=bias[0], gyro_bias=bias[1], accel_bias=bias[2], torque_bias=bias[3],
        counts_per_rev=p.encoder_cpr, imu_delay=p.sensor_delay, encoder_delay=p.sensor_delay,
        torque_delay=p.sensor_delay, attitude_time_constant=p.attitude_time_constant,
        attitude_accel_gate=0.0,
    )


def perturbed_robot(p: SampleParams, nominal: RobotParams) -> RobotParams:
    """The plant's robot of one sample: ``nominal`` with m_B and m_W scaled by ``p.mass_scale``,
    I_2, I_1, I_3 and J_W by ``p.inertia_scale`` and l by ``p.l_scale`` (every other field, and
    the controller's model, stays nominal)."""
    return nominal._replace(
        m_body=nominal.m_body * p.mass_scale, m_wheel=nominal.m_wheel * p.mass_scale,
        I_pitch=nominal.I_pitch * p.inertia_scale, I_roll=nominal.I_roll * p.inertia_scale,
        I_yaw=nominal.I_yaw * p.inertia_scale, J_wheel=nominal.J_wheel * p.inertia_scale,
        l=nominal.l * p.l_scale,
    )


def sample_surface(p: SampleParams):
    """The example's floor with its ice patch (lane 0: both wheels, 1: left, 2: right)."""
    return one_patch_surface(p.patch_start, p.patch_length, p.ice_mu_s, p.ice_mu_k,
                             y_min=jnp.where(p.lane == 1, 0.0, -ACROSS),
                             y_max=jnp.where(p.lane == 2, 0.0, ACROSS))


def run_sample(index, seed: int, dist: Distributions, nominal: RobotParams, controllers,
               plant: str = "longitudinal", scenario: str = "random", duration: float = 8.0,
               evaluate=None, sensors: SensorConfig | None = None):
    """Sample ``index`` under every controller: ``(SampleParams, outcome with a (C,) axis)``.

    ``controllers`` is a :class:`~twipjax.control.interface.Controller` whose ``params`` are
    stacked along a leading controller axis (:func:`~twipjax.control.interface.stack_params`), or
    the paper's ``ControllerParams`` stacked so (shorthand for the paper's law). A law with no
    parameters (``params={}``, a fixed hand-written law) has one set: its outcome's axis is (1,).
    ``evaluate`` (default :func:`twipjax.sim.simulate_summary`) reduces one run; it is called as
    ``evaluate(plant, init, reference, steps, robot, surface, controller, sensors, key)``.
    ``sensors`` (a :class:`SensorConfig`, possibly traced) replaces the sampled sensors: the
    sensor-tolerance study sets one channel and samples the rest of the example.
    """
    evaluate = sim.simulate_summary if evaluate is None else evaluate
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    k_params, _, k_noise = jax.random.split(key, 3)  # three streams, as before the sensor draws
    p = sample_params(k_params, dist, scenario)          # moved into sample_params
    robot = perturbed_robot(p, nominal)
    surface = sample_surface(p)
    sensors = sample_sensors(p) if sensors is None else sensors
    if plant == "longitudinal":
        init = longitudinal.rolling_state(robot, pitch=p.initial_pitch, v=p.v_initial)
    elif plant == "full":
        init = full.rolling_state(robot, pitch=p.initial_pitch, v=p.v_initial)
    else:
        from twipjax.dynamics import mjx_plant

        init = mjx_plant.rolling_state(robot, pitch=p.initial_pitch, v=p.v_initial,
                                       surface=surface)

    def reference(t):
        return Reference(jnp.where(t < p.t_step, p.v_start, p.v_end), jnp.zeros_like(t))

    steps = int(round(duration / float(np.asarray(controllers.dt).reshape(-1)[0])))

    def one(ctrl):
        return evaluate(plant, init, reference, steps, robot, surface, ctrl, sensors, k_noise)

    if not jax.tree.leaves(controllers):  # a fixed law (no parameters): one set, a (1,) axis
        return p, jax.tree.map(lambda a: jnp.expand_dims(a, 0), one(controllers))
    return p, jax.vmap(one)(controllers)


def run_chunk(indices, seed, dist, nominal, controllers, plant="longitudinal", scenario="random",
              duration=8.0, evaluate=None, sensors=None):
    """:func:`run_sample` vmapped over an index array (shard it to spread over devices)."""
    return jax.vmap(lambda i: run_sample(i, seed, dist, nominal, controllers, plant, scenario,
                                         duration, evaluate, sensors))(indices)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # The interval always contains p (also after rounding: at p = 1 the upper end is exactly 1).
    return (max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half)))


def summarize(outcomes: dict, names: list[str], quantiles=(0.05, 0.25, 0.5, 0.75, 0.95)) -> dict:
    """Survival and the task outcome, each with Wilson intervals, and quantiles per controller
    (host-side numpy).

    ``outcomes`` maps each :class:`twipjax.sim.Summary` field to an (N, C) array. A diverged or
    non-finite sample counts as a failure (of survival and of the task) and is left out of the
    quantiles. ``task_done`` counts the runs that did the task upright
    (:func:`twipjax.sim.task_done`); ``abs_final_speed_error_mps`` gives the quantiles of
    |V − V_ref| over each run's last second, and ``distance_ratio`` those of ∫V dt / ∫V_ref dt
    over the samples whose reference travels at least ``sim.TASK_MIN_REF_DISTANCE`` (1 m).
    """
    fell = np.asarray(outcomes["fell"], bool)
    diverged = np.asarray(outcomes["diverged"], bool)
    task = np.asarray(outcomes["task_done"], bool)
    metrics = {k: np.asarray(outcomes[k], float) for k in ("max_abs_pitch", "max_slip",
                                                           "tracking_rms", "final_speed_error")}
    distance = np.asarray(outcomes["distance"], float)
    ref_distance = np.asarray(outcomes["ref_distance"], float)
    finite = np.all([np.isfinite(v) for v in metrics.values()] + [np.isfinite(distance)], axis=0)
    diverged = diverged | ~finite
    renamed = {"max_abs_pitch": "max_abs_pitch_deg", "max_slip": "max_slip_mps",
               "tracking_rms": "tracking_rms_mps", "final_speed_error": "abs_final_speed_error_mps"}
    out = {}

    def quantiles_of(v):
        return {f"q{int(q * 100):02d}": (float(np.quantile(v, q)) if v.size else None)
                for q in quantiles}

    for c, name in enumerate(names):
        ok = ~fell[:, c] & ~diverged[:, c]
        done = task[:, c] & ok
        n = len(ok)
        good = ~diverged[:, c]
        entry = {
            "samples": int(n),
            "survived": int(ok.sum()),
            "survival_rate": float(ok.mean()) if n else float("nan"),
            "survival_wilson95": list(wilson_interval(int(ok.sum()), n)),
            "task_done": int(done.sum()),
            "task_rate": float(done.mean()) if n else float("nan"),
            "task_wilson95": list(wilson_interval(int(done.sum()), n)),
            "diverged": int(diverged[:, c].sum()),
        }
        for key, values in metrics.items():
            v = values[good, c]
            if key == "max_abs_pitch":
                v = np.degrees(v)
            elif key == "final_speed_error":
                v = np.abs(v)
            entry[renamed[key]] = quantiles_of(v)
        moved = good & (np.abs(ref_distance[:, c]) >= sim.TASK_MIN_REF_DISTANCE)
        entry["distance_ratio"] = quantiles_of(distance[moved, c] / ref_distance[moved, c])
        out[name] = entry
    return out
