"""The one summary reduction (``sim.summary_update``): its metrics on hand-computed trajectories,
and that ``simulate_summary``, ``summarize``, ``outcome`` and the switching metrics agree."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import Patch, make_surface
from twipjax.optimize import switching as swm
from twipjax.optimize.outcomes import outcome
from twipjax.scenarios import reference_at, stack

P = paper_robot()
DT = 0.01
# six periods; rows 4 and 5 come after the fall of row 3 and carry values that must not count
PITCH = [0.1, -0.3, 0.2, 0.95, 2.0, -3.0]
SLIP = [[0.1, -0.2], [0.0, 0.5], [-0.7, 0.1], [0.3, 0.2], [9.0, 9.0], [-9.0, 9.0]]
V = [1.0, 1.0, 1.0, 1.0, 5.0, 5.0]
V_REF = [1.5, 0.5, 1.0, 2.0, 0.0, 0.0]
X = [0.01, 0.02, 0.03, 0.04, 0.04, 0.04]


def trajectory(fallen, diverged=None):
    n = len(PITCH)
    zeros = jnp.zeros(n)
    return sim.Trajectory(
        t=DT * jnp.arange(1, n + 1), x=jnp.array(X), y=zeros, yaw=zeros, v=jnp.array(V),
        pitch=jnp.array(PITCH), yaw_rate=zeros, wheel_rate=jnp.zeros((n, 2)), slip=jnp.array(SLIP),
        torque=jnp.zeros((n, 2)), normal_force=zeros, mu_k=jnp.zeros((n, 2)), v_ref=jnp.array(V_REF),
        yaw_rate_ref=zeros, fallen=jnp.array(fallen), info=None, measurement=None,
        diverged=None if diverged is None else jnp.array(diverged))


def test_summary_of_a_fall_by_hand():
    s = sim.summarize(trajectory([False, False, False, True, True, True]))
    assert bool(s.fell) and not bool(s.diverged)
    assert float(s.fall_time) == pytest.approx(0.04, abs=1e-15)  # the period of the fall
    assert float(s.max_abs_pitch) == 0.95  # the fall's own period counts, the frozen rest not
    assert float(s.max_slip) == 0.7
    # V − V_ref over the four periods up to the fall: −0.5, 0.5, 0, −1
    assert float(s.tracking_rms) == pytest.approx(math.sqrt((0.25 + 0.25 + 0.0 + 1.0) / 4), rel=1e-15)
    assert float(s.final_x) == 0.04
    o = outcome(trajectory([False, False, False, True, True, True]))
    assert bool(o.fell) and float(o.fall_time_s) == float(s.fall_time)
    assert float(o.max_abs_pitch_deg) == pytest.approx(math.degrees(0.95), rel=1e-15)
    assert float(o.max_wheel_slip_mps) == 0.7 and float(o.final_position_m) == 0.04


def test_summary_of_a_divergence_and_of_a_full_run_by_hand():
    stopped = [False, False, True, True, True, True]
    s = sim.summarize(trajectory(stopped, diverged=[False, False, True, False, False, False]))
    assert not bool(s.fell) and bool(s.diverged)
    assert float(s.fall_time) == pytest.approx(0.03, abs=1e-15)
    assert float(s.max_abs_pitch) == 0.3 and float(s.max_slip) == 0.7
    assert float(s.tracking_rms) == pytest.approx(math.sqrt(0.5 / 3), rel=1e-15)
    assert bool(outcome(trajectory(stopped, [False, False, True] + [False] * 3)).fell)  # stopped
    s = sim.summarize(trajectory([False] * 6))
    assert not bool(s.fell) and not bool(s.diverged)
    assert float(s.fall_time) == pytest.approx(0.06, abs=1e-15)  # the duration
    assert float(s.max_abs_pitch) == 3.0 and float(s.max_slip) == 9.0
    errors = np.array(V) - np.array(V_REF)
    assert float(s.tracking_rms) == pytest.approx(math.sqrt(np.mean(errors**2)), rel=1e-15)


def test_every_consumer_reduces_the_same_run_the_same_way():
    """pid falls and proposed survives on a long patch of μ_k 0.08 (exact longitudinal model):
    ``simulate_summary``, ``summarize(simulate(...))``, ``outcome`` and the switching metrics
    agree."""
    ice = make_surface([Patch(0.3, 6.3, 0.16, 0.08)])
    steps = 4500
    init = lon.rolling_state(P)
    profile = Reference(jnp.where(jnp.arange(steps) < 3000, 1.0, 2.0), jnp.zeros(steps))
    reference = reference_at(profile)
    ctrls = stack([paper_controller("pid"), paper_controller("proposed")])

    @jax.jit
    def run(c):
        summary = sim.simulate_summary("longitudinal", init, reference, steps, P, ice, c)
        traj = sim.simulate("longitudinal", init, profile, P, ice, c)
        metrics = swm.simulate_switching_metrics("longitudinal", init, reference, steps, P, ice, c)
        return summary, sim.summarize(traj), outcome(traj), metrics

    summary, logged, out, metrics = jax.vmap(run)(ctrls)
    assert np.asarray(summary.fell).tolist() == [True, False]
    for name in sim.Summary._fields:
        # separately compiled loops: measured bit-equal (0); 1e-14 leaves room for reassociation
        np.testing.assert_allclose(getattr(logged, name), getattr(summary, name), rtol=1e-14,
                                   err_msg=name)
    np.testing.assert_array_equal(out.fell, summary.fell)
    np.testing.assert_allclose(out.fall_time_s, summary.fall_time, rtol=1e-14)
    np.testing.assert_allclose(out.max_abs_pitch_deg, np.degrees(summary.max_abs_pitch), rtol=1e-14)
    np.testing.assert_allclose(out.max_wheel_slip_mps, summary.max_slip, rtol=1e-14)
    for name in ("fell", "diverged", "max_abs_pitch", "tracking_rms"):
        np.testing.assert_allclose(getattr(metrics, name), getattr(summary, name), rtol=1e-14,
                                   err_msg=name)
    assert float(summary.fall_time[0]) < steps * 1e-3 and float(summary.fall_time[1]) == 4.5
    assert float(summary.max_abs_pitch[0]) > math.radians(50)
