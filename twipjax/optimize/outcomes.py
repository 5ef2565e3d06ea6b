"""Outcome metrics of a closed-loop run (the paper's §4 criteria), for one trajectory.

All metrics stop counting at the fall (|θ| > 50°): a fallen robot's plant is frozen.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from twipjax.sim import Trajectory


class Outcome(NamedTuple):
    fell: Any  # () bool
    fall_time_s: Any  # () s, NaN-free: the duration if it never fell
    max_abs_pitch_deg: Any  # () deg
    max_wheel_slip_mps: Any  # () m/s, max over both wheels of |wheel-centre velocity − r ω|
    final_position_m: Any  # () m, axle X at the end (or at the fall)


def outcome(traj: Trajectory) -> Outcome:
    fell = traj.fallen[-1]
    first = jnp.argmax(traj.fallen)
    alive = ~traj.fallen
    return Outcome(
        fell=fell,
        fall_time_s=jnp.where(fell, traj.t[first], traj.t[-1]),
        max_abs_pitch_deg=jnp.degrees(jnp.max(jnp.abs(traj.pitch))),
        max_wheel_slip_mps=jnp.max(jnp.where(alive[:, None], jnp.abs(traj.slip), 0.0)),
        final_position_m=traj.x[-1],
    )
