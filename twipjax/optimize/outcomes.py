"""Outcome metrics of a closed-loop run (the paper's §4 criteria), for one trajectory.

They are the :class:`twipjax.sim.Summary` reduction (:func:`twipjax.sim.summarize`) in the units
of the paper's tables: every metric stops counting at the fall (|θ| > 50°), whose period counts.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from twipjax.sim import Trajectory, summarize


class Outcome(NamedTuple):
    """One run's outcome in the paper's units (module docstring).

    ``fell``: () bool, the robot fell (|θ| > 50°) or the state diverged, either of which stops
    the run; ``fall_time_s``: () s, the time of that period, or the run's duration if it never
    fell (never NaN); ``max_abs_pitch_deg``: () deg, the largest |θ|; ``max_wheel_slip_mps``:
    () m/s, the largest wheel slip |wheel-centre velocity − r ω| over both wheels;
    ``final_position_m``: () m, the axle's X at the end of the run, or at the fall.
    """

    fell: Any  # () bool, fell or diverged (the run stopped)
    fall_time_s: Any  # () s, NaN-free: the duration if it never fell
    max_abs_pitch_deg: Any  # () deg
    max_wheel_slip_mps: Any  # () m/s, max over both wheels of |wheel-centre velocity − r ω|
    final_position_m: Any  # () m, axle X at the end (or at the fall)


def outcome(traj: Trajectory) -> Outcome:
    """The :class:`Outcome` of a logged trajectory: its :func:`twipjax.sim.summarize` with the
    pitch in degrees and a divergence counted as a fall."""
    s = summarize(traj)
    return Outcome(
        fell=s.fell | s.diverged,
        fall_time_s=s.fall_time,
        max_abs_pitch_deg=jnp.degrees(s.max_abs_pitch),
        max_wheel_slip_mps=s.max_slip,
        final_position_m=s.final_x,
    )
