"""Outcome metrics of a closed-loop run (the paper's §4 criteria), for one trajectory.

They are the :class:`twipjax.sim.Summary` reduction (:func:`twipjax.sim.summarize`) in the units
of the paper's tables: every metric stops counting at the fall (|θ| > 50°), whose period counts.

Survival and the task
---------------------
Survival (not ``fell``) alone ranks a law that stands still first: it never falls. Every study
therefore reports the **task outcome** beside it, ``task_done``: the run is upright to the end,
it travelled (∫V dt along its heading) at least ``sim.TASK_DISTANCE_FRACTION`` = 0.5 of the
reference's distance ∫V_ref dt, and its mean speed error V − V_ref over the last
``sim.TASK_WINDOW_S`` = 1 s is within ``sim.TASK_SPEED_FRACTION`` = a quarter of the set-point's
speed there, or of 1 m/s where that is larger (``sim.speed_tolerance``). The progress bound
fails a law that does not drive (0 of the reference's 13 m in the paper's acceleration scenario);
the speed bound fails one that does not stop when told to (the deceleration scenario's V_ref = 0
after 3 s) or never reaches the set-point. A reference that travels less than
``sim.TASK_MIN_REF_DISTANCE`` = 1 m asks only to balance and track its speed: the progress
bound does not apply, and standing still then does the task.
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
    ``final_position_m``: () m, the axle's X at the end of the run, or at the fall;
    ``task_done``: () bool, the task outcome (module docstring); ``distance_m``: () m, ∫V dt up
    to the fall; ``ref_distance_m``: () m, ∫V_ref dt over the run; ``final_speed_error_mps``:
    () m/s, the mean V − V_ref over the run's last second; ``final_ref_speed_mps``: () m/s, the
    mean V_ref there.
    """

    fell: Any  # () bool, fell or diverged (the run stopped)
    fall_time_s: Any  # () s, NaN-free: the duration if it never fell
    max_abs_pitch_deg: Any  # () deg
    max_wheel_slip_mps: Any  # () m/s, max over both wheels of |wheel-centre velocity − r ω|
    final_position_m: Any  # () m, axle X at the end (or at the fall)
    task_done: Any  # () bool, upright, drove and tracked (module docstring)
    distance_m: Any  # () m, ∫ V dt up to the fall
    ref_distance_m: Any  # () m, ∫ V_ref dt
    final_speed_error_mps: Any  # () m/s, mean V − V_ref over the last second
    final_ref_speed_mps: Any  # () m/s, mean V_ref over the last second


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
        task_done=s.task_done,
        distance_m=s.distance,
        ref_distance_m=s.ref_distance,
        final_speed_error_mps=s.final_speed_error,
        final_ref_speed_mps=s.final_ref_speed,
    )
