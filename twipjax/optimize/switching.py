"""Chattering of the limiter's switch: the switch variants as data and their metrics.

The paper's on-off limiter makes the pitch oscillate (its concluding remarks); filtering the
indicator is suggested but delays the detection. The variants below are all one law
(:func:`twipjax.control.controller.limiter_gate`) with other :class:`SwitchingParams`:

==============  ==========================================  =====================================
variant         switch                                       tuned by ``experiments/chattering.py``
==============  ==========================================  =====================================
``plain``       the paper's ``H(max η − η*)``                η*
``hysteresis``  on above η*, off below ρ_off η*              η*, ρ_off
``filtered``    η low-passed with τ_ζ before the switch      η*, τ_ζ
``blend``       ``clip((η − η*) / w, 0, 1)``                 η*, w
``adaptive``    plain switch, η*_k = η* + k_μ μ̂ + k_a d      η*, k_μ, k_a
==============  ==========================================  =====================================

Metrics of one run (:func:`simulate_switching_metrics`, a reduction with bounded memory), with
``gate`` the limiter gate of each period and dt the control period:

* ``switchings_per_s``: periods where ``gate >= 0.5`` changes, per second alive;
  ``gate_variation_per_s``: ``Σ |gate_k − gate_{k−1}|`` per second (the same for an on-off gate;
  for the blend it also counts partial moves).
* ``pitch_oscillation_rms`` (rad): RMS of the band-passed pitch (first-order high-pass at
  ``band[0]`` Hz, then first-order low-pass at ``band[1]`` Hz; default 2–50 Hz, which removes the
  slow lean of an acceleration) over the *limiting episode*: the periods from the first to the
  last period with ``gate >= 0.5`` (0 if the limiter never engaged).
* ``detection_delay_s``: from the slip onset (the first period in which the true wheel slip
  ``max_i |s_i|`` exceeds ``slip_onset`` m/s) to the first period at or after it with
  ``gate >= 0.5``; ``detected`` is False (and the delay is the time left) if that never happens,
  ``slipped`` is False if the slip never exceeded the onset level.
* ``fell``, ``diverged``, ``max_abs_pitch`` (rad) and ``tracking_rms`` (m/s): the
  :class:`twipjax.sim.Summary` reduction itself (:func:`twipjax.sim.summary_update`). Nothing
  after a fall is counted.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from twipjax import sim
from twipjax.control.controller import SwitchingParams, as_controller


class Variant(NamedTuple):
    """A switch variant of the module docstring's table: ``switching``, the untuned
    :class:`SwitchingParams` it starts from, and ``fields``, the names (of
    :data:`twipjax.optimize.tuning.TUNABLE`) that the tuning pipeline tunes for it."""

    switching: SwitchingParams  # the untuned starting point
    fields: tuple  # what the tuning pipeline tunes (names of tuning.TUNABLE)


VARIANTS = {
    "plain": Variant(SwitchingParams(), ("eta_threshold",)),
    "hysteresis": Variant(SwitchingParams(release_ratio=0.5), ("eta_threshold", "release_ratio")),
    "filtered": Variant(SwitchingParams(indicator_time_constant=0.005),
                        ("eta_threshold", "indicator_time_constant")),
    "blend": Variant(SwitchingParams(blend_width=0.1), ("eta_threshold", "blend_width")),
    "adaptive": Variant(SwitchingParams(friction_gain=0.3, demand_gain=0.3),
                        ("eta_threshold", "friction_gain", "demand_gain")),
}
SLIP_ONSET = 0.01
"""m/s: true wheel slip that counts as the onset of a slip event."""
BAND_HZ = (2.0, 50.0)


def variant(name: str) -> Variant:
    """The variant called ``name``; ``ValueError`` for an unknown one."""
    if name not in VARIANTS:
        raise ValueError(f"unknown switch variant {name!r}; expected one of {list(VARIANTS)}")
    return VARIANTS[name]


class SwitchingMetrics(NamedTuple):
    """The chattering metrics of one run (module docstring defines each), all () arrays.

    ``fell``, ``diverged`` (bool), ``max_abs_pitch`` (rad) and ``tracking_rms`` (m/s): the
    :class:`twipjax.sim.Summary` of the run; ``switchings_per_s`` and ``gate_variation_per_s``
    (1/s, per second alive); ``pitch_oscillation_rms`` (rad, band-passed pitch over the limiting
    episode); ``limiting_episode_s`` (s, from the first to the last engaged period, 0 if the
    limiter never engaged); ``slipped``, ``detected`` (bool) and ``detection_delay_s`` (s, the
    slip onset to the first engaged period; the time left if never detected, 0 without slip).
    """

    fell: Any  # () bool
    diverged: Any  # () bool
    max_abs_pitch: Any  # () rad
    tracking_rms: Any  # () m/s
    switchings_per_s: Any  # () 1/s
    gate_variation_per_s: Any  # () 1/s
    pitch_oscillation_rms: Any  # () rad, over the limiting episode
    limiting_episode_s: Any  # () s, first to last engaged period
    slipped: Any  # () bool
    detected: Any  # () bool
    detection_delay_s: Any  # () s


class _Acc(NamedTuple):
    hp_prev_in: Any
    hp: Any
    bp: Any
    gate_prev: Any
    switchings: Any
    variation: Any
    sq_osc: Any  # Σ bp² since the first engagement
    n_osc: Any
    sq_osc_last: Any  # ... up to the last engagement
    n_osc_last: Any
    engaged_ever: Any
    onset_k: Any  # -1: no onset yet
    detect_k: Any  # -1: not detected yet
    summary: sim.SummaryAcc  # fell, diverged, max |θ|, tracking error (the shared reduction)


def simulate_switching_metrics(plant_name, initial_state, reference, steps, robot, surface,
                               controller, sensors=None, key=None, *, slip_onset=SLIP_ONSET,
                               band=BAND_HZ) -> SwitchingMetrics:
    """The closed loop reduced to :class:`SwitchingMetrics` (module docstring)."""
    dt = as_controller(controller)[0].control_period()
    a_hp = 1.0 / (1.0 + 2.0 * math.pi * band[0] * dt)  # τ / (τ + dt), τ = 1 / (2π f)
    b_lp = dt / (1.0 / (2.0 * math.pi * band[1]) + dt)
    zero, no = jnp.zeros(()), jnp.zeros((), bool)
    minus = jnp.full((), -1, jnp.int32)
    pitch0 = sim.get_plant(plant_name).kinematics(initial_state, initial_state, jnp.zeros(2),
                                                  jnp.ones(()), robot, dt).pitch
    acc0 = _Acc(pitch0, zero, zero, zero, zero, zero,
                zero, zero, zero, zero, no, minus, minus, sim.summary_init(steps * dt))

    def reduce(acc: _Acc, row, k, was_stopped, bad):
        alive = ~was_stopped
        live = alive.astype(zero.dtype)
        hp = a_hp * (acc.hp + row.pitch - acc.hp_prev_in)
        bp = acc.bp + b_lp * (hp - acc.bp)
        gate = row.info.limiter
        on = gate >= 0.5
        flip = (on != (acc.gate_prev >= 0.5)) & alive
        engaged_ever = acc.engaged_ever | (on & alive)
        sq = acc.sq_osc + jnp.where(engaged_ever & alive, bp**2, 0.0)
        n = acc.n_osc + (engaged_ever & alive)
        last = on & alive
        slip = jnp.max(jnp.abs(row.slip))
        k = jnp.asarray(k, jnp.int32)
        onset_k = jnp.where((acc.onset_k < 0) & alive & (slip > slip_onset), k, acc.onset_k)
        detect_k = jnp.where((onset_k >= 0) & (acc.detect_k < 0) & on & alive, k, acc.detect_k)
        return _Acc(
            hp_prev_in=row.pitch, hp=hp, bp=bp, gate_prev=gate,
            switchings=acc.switchings + flip,
            variation=acc.variation + live * jnp.abs(gate - acc.gate_prev),
            sq_osc=sq, n_osc=n,
            sq_osc_last=jnp.where(last, sq, acc.sq_osc_last),
            n_osc_last=jnp.where(last, n, acc.n_osc_last),
            engaged_ever=engaged_ever, onset_k=onset_k, detect_k=detect_k,
            summary=sim.summary_update(acc.summary, row, was_stopped, bad),
        )

    kwargs = {} if sensors is None else {"sensors": sensors}
    acc = sim.simulate_reduce(plant_name, initial_state, reference, steps, robot, surface,
                              controller, reduce, acc0, key=key, **kwargs)
    summary = sim.summary_result(acc.summary, steps * dt)
    alive = acc.summary.alive
    seconds = jnp.maximum(alive, 1.0) * dt
    detected = acc.detect_k >= 0
    slipped = acc.onset_k >= 0
    end = jnp.where(acc.summary.stopped, alive, steps)
    delay = jnp.where(detected, acc.detect_k - acc.onset_k, end - acc.onset_k) * dt
    return SwitchingMetrics(
        fell=summary.fell,
        diverged=summary.diverged,
        max_abs_pitch=summary.max_abs_pitch,
        tracking_rms=summary.tracking_rms,
        switchings_per_s=acc.switchings / seconds,
        gate_variation_per_s=acc.variation / seconds,
        pitch_oscillation_rms=jnp.sqrt(acc.sq_osc_last / jnp.maximum(acc.n_osc_last, 1.0)),
        limiting_episode_s=acc.n_osc_last * dt,
        slipped=slipped,
        detected=detected,
        detection_delay_s=jnp.where(slipped, delay, 0.0),
    )
