"""The closed loop's static options: ``unroll``, ``substeps`` and ``fall_angle``."""

import math

import jax
import jax.numpy as jnp
import numpy as np

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import Patch, make_surface
from twipjax.scenarios import reference_at

P = paper_robot()
ICE = make_surface([Patch(0.3, 6.3, 0.16, 0.08)])  # pid falls here after the step at 1.5 s


def profile(steps, t_step=1500):
    return Reference(jnp.where(jnp.arange(steps) < t_step, 1.0, 2.0), jnp.zeros(steps))


def test_unroll_does_not_change_the_result():
    """1001 periods (not a multiple of the unroll factor), pid slipping on ice: the same summary
    (the fused loop compiles differently: measured 5.8e-15 relative)."""
    steps = 1001
    reference = reference_at(profile(steps, t_step=300))
    c = paper_controller("pid")
    ice = make_surface([Patch(-1.0, 100.0, 0.16, 0.08)])
    run = jax.jit(lambda u: sim.simulate_summary("longitudinal", lon.rolling_state(P), reference,
                                                 steps, P, ice, c, unroll=u), static_argnums=0)
    base, fused = run(1), run(4)
    assert float(base.max_slip) > 0.5  # a slip event, not a quiet run
    for name, a, b in zip(sim.Summary._fields, base, fused):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=0, err_msg=name)


def test_substeps_converge_at_first_order():
    """The passive pendulum (gains of 1e-9: no torque) falling from 0.05 rad for 0.3 s: with the
    torque held, the sub-steps integrate at dt / n, and semi-implicit Euler's error halves with
    the step, so the difference 1 -> 2 sub-steps is twice 2 -> 4 (measured ratio 1.998)."""
    steps = 300
    c = paper_controller("pid", gains=np.full(4, -1e-9))
    ref = Reference(jnp.zeros(steps), jnp.zeros(steps))
    run = jax.jit(lambda n: sim.simulate("longitudinal", lon.rolling_state(P, pitch=0.05), ref, P,
                                         make_surface(), c, substeps=n), static_argnums=0)
    pitch = {n: np.asarray(run(n).pitch) for n in (1, 2, 4)}
    assert pitch[4][-1] > 0.2  # it does fall
    d = [np.max(np.abs(pitch[a] - pitch[b])) for a, b in ((1, 2), (2, 4))]
    assert d[1] > 1e-5  # the sub-step really changes the integration
    np.testing.assert_allclose(d[0] / d[1], 2.0, rtol=0.01)


def test_fall_angle_stops_the_run_at_that_angle():
    """With a 10° cut-off the run stops at the first period past 10°, the plant is frozen from then
    on, the torques are zero, and the summary reports that period."""
    steps = 3000
    c = paper_controller("pid")
    ref = profile(steps)
    fall = math.radians(10.0)
    traj = jax.jit(lambda: sim.simulate("longitudinal", lon.rolling_state(P), ref, P, ICE, c,
                                        fall_angle=fall))()
    summarize = jax.jit(lambda angle: sim.simulate_summary(
        "longitudinal", lon.rolling_state(P), reference_at(ref), steps, P, ICE, c,
        fall_angle=angle))  # the angle is traced: one compile for both cut-offs
    summary = summarize(fall)
    pitch, fallen = np.abs(np.asarray(traj.pitch)), np.asarray(traj.fallen)
    k = int(np.argmax(fallen))
    assert fallen[k] and np.all(fallen[k:]) and not np.any(fallen[:k])
    assert pitch[k] > fall and np.all(pitch[:k] <= fall)
    assert np.all(pitch[k:] == pitch[k]) and np.all(np.asarray(traj.x)[k:] == np.asarray(traj.x)[k])
    assert np.all(np.asarray(traj.torque)[k + 1:] == 0.0)
    assert bool(summary.fell) and float(summary.fall_time) == float(traj.t[k])
    np.testing.assert_allclose(summary.max_abs_pitch, pitch[k], rtol=1e-14)  # another compile
    # the paper's 50° cut-off lets the same run lean further before it falls, later
    default = summarize(sim.FALL_ANGLE)
    assert float(default.max_abs_pitch) > math.radians(50)
    assert float(default.fall_time) > float(summary.fall_time)
