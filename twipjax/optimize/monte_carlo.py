"""Batched Monte-Carlo robustness studies: sampled surfaces, references, robots and sensors.

Every sample ``i`` is drawn from ``fold_in(PRNGKey(seed), i)`` alone, so a sample's parameters and
outcome do not depend on the chunk size, the batch size or the number of devices. ``run_chunk`` is
a pure function of an index array (the caller applies ``jit`` and shards the indices);
:func:`wilson_interval` and :func:`summarize` turn outcomes into statistics. No I/O here.

Distributions (``Distributions``; every range is ``(low, high)``, sampled uniformly):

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
``noise_scale``       (0.0, 1.0)             × the noise of ``realistic_sensors()``
``bias_scale``        (0.0, 1.0)             × bias levels (0.05 m/s², 0.002 rad/s, 0.005 rad,
                                             0.1 N·m), each with a random sign
``initial_pitch_deg`` (-3.0, 3.0) deg        initial pitch
====================  =====================  ==============================================

The controller keeps the *nominal* robot as its model while the plant is perturbed (model
mismatch), and every sensor has its one-sample delay.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from twipjax import sim
from twipjax.control.controller import ControllerParams, Reference
from twipjax.dynamics import full, longitudinal
from twipjax.dynamics.params import RobotParams
from twipjax.dynamics.sensors import SensorConfig, realistic_sensors
from twipjax.dynamics.surface import FLOOR, Patch, make_surface

PLANTS = ("longitudinal", "full", "mjx")
SCENARIOS = ("random", "acceleration", "deceleration", "solo_wheel")


class Distributions(NamedTuple):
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
    noise_scale: tuple = (0.0, 1.0)
    bias_scale: tuple = (0.0, 1.0)
    initial_pitch_deg: tuple = (-3.0, 3.0)


_RANGES = ("ice_mu_s", "ice_mu_k_ratio", "patch_start", "patch_length", "v_start", "v_step",
           "t_step", "noise_scale", "bias_scale", "initial_pitch_deg")
_SCALARS = ("one_wheel_prob", "mass_rel", "inertia_rel", "l_rel")


def distributions_from_dict(overrides: dict, base: Distributions | None = None) -> Distributions:
    """Validated distributions: ``base`` (the defaults) with ``overrides`` applied.

    Raises ``ValueError`` naming the field for an unknown field, a malformed range, a non-finite
    value, μ < 0, μ_k > μ_s (a ratio above 1), a probability outside [0, 1], a relative spread
    outside [0, 1), or a negative patch length.
    """
    base = Distributions() if base is None else base
    unknown = sorted(set(overrides) - set(Distributions._fields))
    if unknown:
        raise ValueError(f"distribution field {unknown[0]!r}: unknown field "
                         f"(known: {', '.join(Distributions._fields)})")
    values = base._asdict()
    for name, raw in overrides.items():
        if name in _RANGES:
            if (not isinstance(raw, (list, tuple)) or len(raw) != 2
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in raw)):
                raise ValueError(f"distribution field {name!r}: expected [low, high], got {raw!r}")
            values[name] = (float(raw[0]), float(raw[1]))
        else:
            if not isinstance(raw, (int, float)) or isinstance(raw, bool):
                raise ValueError(f"distribution field {name!r}: expected a number, got {raw!r}")
            values[name] = float(raw)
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


def _uniform(key, bounds):
    return jax.random.uniform(key, (), minval=bounds[0], maxval=bounds[1])


def sample_params(key, dist: Distributions, scenario: str = "random") -> SampleParams:
    """Draw one example's parameters from its own key (see the module docstring)."""
    k = jax.random.split(key, 16)
    mu_s = _uniform(k[0], dist.ice_mu_s)
    lane = jnp.where(jax.random.uniform(k[4]) < dist.one_wheel_prob,
                     1 + (jax.random.uniform(k[5]) < 0.5).astype(jnp.int32), 0)
    v0 = _uniform(k[6], dist.v_start)
    v1 = jnp.maximum(v0 + _uniform(k[7], dist.v_step), 0.0)
    t_step = _uniform(k[8], dist.t_step)
    v_init = v0
    if scenario in ("acceleration", "solo_wheel"):  # the paper's profiles (§4.1, §4.4)
        v_init, v0, v1, t_step = jnp.zeros(()), jnp.ones(()), jnp.full((), 2.0), jnp.full((), 3.0)
    elif scenario == "deceleration":  # §4.2
        v_init, v0, v1, t_step = jnp.ones(()), jnp.ones(()), jnp.zeros(()), jnp.full((), 3.0)
    if scenario == "solo_wheel":
        lane = jnp.ones((), jnp.int32)
    elif scenario in ("acceleration", "deceleration"):
        lane = jnp.zeros((), jnp.int32)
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
    )


def sample_sensors(p: SampleParams, key) -> SensorConfig:
    base = realistic_sensors()
    signs = jnp.where(jax.random.uniform(key, (4,)) < 0.5, -1.0, 1.0)
    return base._replace(
        accel_noise=p.noise_scale * base.accel_noise,
        gyro_noise=p.noise_scale * base.gyro_noise,
        pitch_noise=p.noise_scale * base.pitch_noise,
        torque_noise=p.noise_scale * base.torque_noise,
        accel_bias=p.bias_scale * 0.05 * signs[0],
        gyro_bias=p.bias_scale * 0.002 * signs[1],
        pitch_bias=p.bias_scale * 0.005 * signs[2],
        torque_bias=p.bias_scale * 0.1 * signs[3],
    )


def perturbed_robot(p: SampleParams, nominal: RobotParams) -> RobotParams:
    return nominal._replace(
        m_body=nominal.m_body * p.mass_scale, m_wheel=nominal.m_wheel * p.mass_scale,
        I_pitch=nominal.I_pitch * p.inertia_scale, I_roll=nominal.I_roll * p.inertia_scale,
        I_yaw=nominal.I_yaw * p.inertia_scale, J_wheel=nominal.J_wheel * p.inertia_scale,
        l=nominal.l * p.l_scale,
    )


_TEMPLATE = make_surface([Patch(1.0, 2.0, 0.2, 0.1)], floor=FLOOR)


def sample_surface(p: SampleParams):
    big = 1.0e6
    y_min = jnp.where(p.lane == 1, 0.0, -big)
    y_max = jnp.where(p.lane == 2, 0.0, big)
    t = _TEMPLATE
    return t._replace(
        patch_x_start=t.patch_x_start.at[0].set(p.patch_start),
        patch_x_end=t.patch_x_end.at[0].set(p.patch_start + p.patch_length),
        patch_y_min=t.patch_y_min.at[0].set(y_min),
        patch_y_max=t.patch_y_max.at[0].set(y_max),
        patch_mu_s=t.patch_mu_s.at[0].set(p.ice_mu_s),
        patch_mu_k=t.patch_mu_k.at[0].set(p.ice_mu_k),
    )


def run_sample(index, seed: int, dist: Distributions, nominal: RobotParams, controllers,
               plant: str = "longitudinal", scenario: str = "random", duration: float = 8.0,
               evaluate=None):
    """Sample ``index`` under every controller: ``(SampleParams, outcome with a (C,) axis)``.

    ``controllers`` is a ``ControllerParams`` pytree stacked along a leading controller axis.
    ``evaluate`` (default :func:`twipjax.sim.simulate_summary`) reduces one run; it is called as
    ``evaluate(plant, init, reference, steps, robot, surface, controller, sensors, key)``.
    """
    evaluate = sim.simulate_summary if evaluate is None else evaluate
    key = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    k_params, k_sensors, k_noise = jax.random.split(key, 3)
    p = sample_params(k_params, dist, scenario)
    robot = perturbed_robot(p, nominal)
    surface = sample_surface(p)
    sensors = sample_sensors(p, k_sensors)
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

    def one(ctrl: ControllerParams):
        return evaluate(plant, init, reference, steps, robot, surface, ctrl, sensors, k_noise)

    return p, jax.vmap(one)(controllers)


def run_chunk(indices, seed, dist, nominal, controllers, plant="longitudinal", scenario="random",
              duration=8.0, evaluate=None):
    """:func:`run_sample` vmapped over an index array (shard it to spread over devices)."""
    return jax.vmap(lambda i: run_sample(i, seed, dist, nominal, controllers, plant, scenario,
                                         duration, evaluate))(indices)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(outcomes: dict, names: list[str], quantiles=(0.05, 0.25, 0.5, 0.75, 0.95)) -> dict:
    """Survival with Wilson intervals and quantiles per controller (host-side numpy).

    ``outcomes`` maps each :class:`twipjax.sim.Summary` field to an (N, C) array. A diverged or
    non-finite sample counts as a failure and is left out of the quantiles.
    """
    fell = np.asarray(outcomes["fell"], bool)
    diverged = np.asarray(outcomes["diverged"], bool)
    metrics = {k: np.asarray(outcomes[k], float) for k in ("max_abs_pitch", "max_slip",
                                                           "tracking_rms")}
    finite = np.all([np.isfinite(v) for v in metrics.values()], axis=0)
    diverged = diverged | ~finite
    out = {}
    for c, name in enumerate(names):
        ok = ~fell[:, c] & ~diverged[:, c]
        n = len(ok)
        good = ~diverged[:, c]
        entry = {
            "samples": int(n),
            "survived": int(ok.sum()),
            "survival_rate": float(ok.mean()) if n else float("nan"),
            "survival_wilson95": list(wilson_interval(int(ok.sum()), n)),
            "diverged": int(diverged[:, c].sum()),
        }
        for key, values in metrics.items():
            v = values[good, c]
            if key == "max_abs_pitch":
                v = np.degrees(v)
                key = "max_abs_pitch_deg"
            elif key == "max_slip":
                key = "max_slip_mps"
            else:
                key = "tracking_rms_mps"
            entry[key] = {f"q{int(q * 100):02d}": (float(np.quantile(v, q)) if v.size else None)
                          for q in quantiles}
        out[name] = entry
    return out
