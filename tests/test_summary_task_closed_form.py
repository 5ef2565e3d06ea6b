"""The task outcome's reduction (``sim.summary_init``, ``summary_update``, ``summary_result``,
``summarize``) and its Monte-Carlo statistics (``monte_carlo.summarize``) against closed forms.

On hand-made trajectories: the settling window's fallback to the last period alive when the run
stopped before the window opened, a window holding a single period alive, a one-period run,
∫V_ref dt over the whole run (after a fall too), frozen rows after a fall that must not count,
the window's period count at the simulator's own t = (k + 1) dt in float32 and float64, and a
zero reference. On a closed loop: ∫V dt is the axle's displacement (semi-implicit Euler:
x_{k+1} = x_k + dt V_{k+1}, the row of period k logs both) and ∫V_ref dt is the step
reference's area. On hand-made (N, C) outcomes: every field of ``mc.summarize`` by hand.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.control.interface import Controller
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import make_surface
from twipjax.optimize import monte_carlo as mc

DT = 0.25  # s: 8 periods of 2 s; the task's window (the last 1 s) holds the last 4
EXACT = 1e-14  # relative: sums of a few terms in another order
LOOP = 1e-9  # relative: ∫V dt against the integrator's x over a few thousand periods


def trajectory(v, v_ref, fallen=None, t=None):
    n = len(v)
    zeros = jnp.zeros(n)
    fallen = [False] * n if fallen is None else fallen
    t = DT * jnp.arange(1, n + 1) if t is None else t
    return sim.Trajectory(
        t=t, x=jnp.cumsum(DT * jnp.array(v, float)), y=zeros, yaw=zeros,
        v=jnp.array(v, float), pitch=zeros, yaw_rate=zeros, wheel_rate=jnp.zeros((n, 2)),
        slip=jnp.zeros((n, 2)), torque=jnp.zeros((n, 2)), normal_force=zeros,
        mu_k=jnp.zeros((n, 2)), v_ref=jnp.array(v_ref, float), yaw_rate_ref=zeros,
        fallen=jnp.array(fallen), info=None, measurement=None)


def test_a_fall_before_the_window_reports_its_last_periods_error():
    """A robot that falls at t = 0.75 s of 2 s has no period alive in the last second: its
    final speed error and set-point are those of its last period alive (the fall's: −1.1 m/s
    at 1.4 m/s), not the frozen rows' nor 0. ∫V dt stops at the fall, ∫V_ref dt covers the
    whole run."""
    v = [1.0, 0.6, 0.3, 9.0, 9.0, 9.0, 9.0, 9.0]  # rows after the fall carry garbage
    v_ref = [1.0, 1.2, 1.4, 3.0, 3.0, 3.0, 3.0, 3.0]
    s = sim.summarize(trajectory(v, v_ref, fallen=[False, False, True] + [True] * 5))
    assert bool(s.fell) and not bool(s.task_done)
    assert float(s.final_speed_error) == pytest.approx(0.3 - 1.4, rel=EXACT)
    assert float(s.final_ref_speed) == pytest.approx(1.4, rel=EXACT)
    assert float(s.distance) == pytest.approx(DT * (1.0 + 0.6 + 0.3), rel=EXACT)
    assert float(s.ref_distance) == pytest.approx(DT * (1.0 + 1.2 + 1.4 + 5 * 3.0), rel=EXACT)
    assert float(s.fall_time) == pytest.approx(3 * DT, rel=EXACT)


def test_a_fall_inside_the_window_averages_only_the_periods_alive():
    """Falls at the first and second period of the last second: the window's means hold those
    one and two periods alive (error −0.4 at 1.2 m/s; (−0.4 − 0.2) / 2 at (1.2 + 1.6) / 2 m/s),
    not the frozen rows after them."""
    v_ref = [1.0] * 4 + [1.2, 1.6] + [3.0] * 2
    s = sim.summarize(trajectory([1.0] * 4 + [0.8] + [7.0] * 3, v_ref,
                                 fallen=[False] * 4 + [True] * 4))
    assert float(s.final_speed_error) == pytest.approx(-0.4, rel=1e-12)
    assert float(s.final_ref_speed) == pytest.approx(1.2, rel=1e-12)
    s = sim.summarize(trajectory([1.0] * 4 + [0.8, 1.4] + [7.0] * 2, v_ref,
                                 fallen=[False] * 5 + [True] * 3))
    assert float(s.final_speed_error) == pytest.approx(-0.3, rel=1e-12)
    assert float(s.final_ref_speed) == pytest.approx(1.4, rel=1e-12)
    assert float(s.distance) == pytest.approx(DT * (4.0 + 0.8 + 1.4), rel=EXACT)


def test_a_one_period_run():
    """A run of a single 0.25 s period: ∫V dt = V dt, ∫V_ref dt = V_ref dt, and the period is
    the whole settling window (the run is shorter than it)."""
    s = sim.summarize(trajectory([0.4], [1.0]))
    assert float(s.distance) == pytest.approx(0.4 * DT, rel=EXACT)
    assert float(s.ref_distance) == pytest.approx(1.0 * DT, rel=EXACT)
    assert float(s.final_speed_error) == pytest.approx(-0.6, rel=EXACT)
    assert float(s.final_ref_speed) == pytest.approx(1.0, rel=EXACT)
    assert float(s.fall_time) == DT and not bool(s.fell)


def test_summary_init_opens_the_window_one_task_window_before_the_end():
    acc = sim.summary_init(8.0)
    assert float(acc.window_start) == pytest.approx(8.0 - sim.TASK_WINDOW_S, abs=0)
    assert acc.diverged.dtype == bool and acc.stopped.dtype == bool
    assert not bool(acc.diverged) and not bool(acc.stopped)
    for name in SUMMARY_SUMS:
        value = getattr(acc, name)
        assert value.dtype == jnp.zeros(()).dtype and float(value) == 0.0, name


SUMMARY_SUMS = ("max_pitch", "max_slip", "sq_err", "alive", "fall_time", "final_x", "sum_v",
                "sum_v_ref", "periods", "window_err", "window_ref", "window_periods", "last_err",
                "last_ref")


@pytest.mark.parametrize("x64", [False, True])
def test_the_window_holds_the_last_second_at_the_simulators_timestamps(x64):
    """t = (k + 1) dt at dt = 1 ms over 3 s (float32 and float64, as ``simulate`` logs it): the
    settling window holds exactly the last 1000 periods, whatever the rounding of t. V − V_ref is
    +1 m/s at V_ref = 2 m/s in them and −5 m/s at 0.5 m/s before, so one period across the edge
    shows."""
    n, w = 3000, 1000
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        t = (jnp.arange(n) + 1) * jnp.asarray(1e-3, dtype)
        last = np.arange(n) >= n - w
        v_ref = np.where(last, 2.0, 0.5)
        traj = trajectory(v_ref + np.where(last, 1.0, -5.0), v_ref, t=t)
        traj = jax.tree.map(lambda a: a.astype(dtype) if a.dtype.kind == "f" else a, traj)
        s = sim.summarize(traj)
        assert float(s.final_speed_error) == pytest.approx(1.0, rel=1e-6)
        assert float(s.final_ref_speed) == pytest.approx(2.0, rel=1e-6)


def test_progress_is_counted_in_the_references_direction():
    """With V_ref = 0 throughout (∫V_ref dt = 0) the progress bound is met by standing still
    and by creeping forward (the speed bound still applies); against a reference that backs
    4 m up, 1 m back is short of half of it and 2.5 m back is past it."""
    no = jnp.zeros(3, bool)
    got = sim.task_done(no, no, jnp.array([0.0, 0.3, 0.3]), jnp.zeros(3),
                        jnp.array([0.0, 0.1, 0.3]), jnp.zeros(3))
    assert np.asarray(got).tolist() == [True, True, False]
    no = jnp.zeros(2, bool)
    got = sim.task_done(no, no, jnp.array([-1.0, -2.5]), jnp.full(2, -4.0), jnp.zeros(2),
                        jnp.full(2, -1.0))
    assert np.asarray(got).tolist() == [False, True]


def _zero_torque_step(state, measurement, reference, params, temperature):
    return state, jnp.zeros(2), ()


ZERO_TORQUE = Controller(init=lambda measurement, params, wheel_rate=(0.0, 0.0): (),
                         step=_zero_torque_step, params={}, name="zero_torque")


def test_closed_loop_distance_is_the_axles_displacement():
    """∫V dt over the periods alive is the axle's displacement x − x₀ (the plant's
    semi-implicit Euler), for a run that tracks a 0.5 → 1 m/s step at 0.5 s (the paper's law)
    and one with no torque that falls from 0.2 rad (up to the fall); ∫V_ref dt is the step's
    area, 0.5 · 0.5 + 1 · (T − 0.5) m, however the run ends."""
    robot = paper_robot()
    steps = 2500
    duration = steps * 1e-3

    def reference(t):
        return Reference(jnp.where(t < 0.5, 0.5, 1.0), jnp.zeros_like(t))

    area = 0.5 * 0.5 + 1.0 * (duration - 0.5)
    floor = make_surface()
    x0 = 0.3
    for law, init in ((paper_controller("proposed"), lon.rolling_state(robot, x=x0, v=0.5)),
                      (ZERO_TORQUE, lon.rolling_state(robot, x=x0, pitch=0.2, v=0.5))):
        s = jax.jit(lambda i, c: sim.simulate_summary("longitudinal", i, reference, steps, robot,
                                                      floor, c))(init, law)
        assert float(s.distance) == pytest.approx(float(s.final_x) - x0, rel=LOOP)
        assert float(s.ref_distance) == pytest.approx(area, rel=1e-12)
        if law is ZERO_TORQUE:
            assert bool(s.fell) and float(s.fall_time) < 1.0 and not bool(s.task_done)
        else:
            assert not bool(s.fell) and bool(s.task_done)
            assert float(s.distance) > 0.5 * area


# -- monte_carlo.summarize on hand-made outcomes ---------------------------------------------

def _outcomes():
    """Five samples of two laws. Law "a": 0 done; 1 fell (its task flag set, as a buggy
    reduction might); 2 diverged (task flag set); 3 upright, not done, moved 0.5 m (< 1 m:
    out of the distance ratio); 4 upright and done but with a NaN slip (a non-finite sample
    counts as diverged). Law "b": all five upright and done, the last backing up 0.7 m of
    1 m. The flags are 0/1 numbers, as a JSON or CSV round trip gives them back:
    ``summarize`` reads them as booleans."""
    a = dict(fell=[0, 1, 0, 0, 0], diverged=[0, 0, 1, 0, 0], task_done=[1, 1, 1, 0, 1],
             max_abs_pitch=[0.1, 1.0, 0.5, 0.3, 0.2], max_slip=[0.2, 0.4, 0.6, 0.8, np.nan],
             tracking_rms=[0.3, 0.1, 0.2, 0.4, 0.5], final_speed_error=[-0.1, 0.2, 0.0, 0.4, 0.0],
             distance=[2.0, -3.0, 1.0, 0.5, 1.0], ref_distance=[4.0, -2.0, 4.0, 0.5, 4.0])
    b = dict(fell=[0] * 5, diverged=[0] * 5, task_done=[1] * 5,
             max_abs_pitch=[0.1, 0.2, 0.3, 0.4, 0.5], max_slip=[0.1] * 5,
             tracking_rms=[0.1] * 5, final_speed_error=[-0.2, -0.1, 0.0, 0.1, 0.2],
             distance=[4.0, 4.0, 3.0, 5.0, -0.7], ref_distance=[4.0] * 4 + [-1.0])
    return {k: np.stack([np.asarray(a[k], float), np.asarray(b[k], float)], axis=1) for k in a}


Q_KEYS = ["q05", "q25", "q50", "q75", "q95"]


def test_monte_carlo_summary_by_hand():
    """Survival = upright and finite; the task counts only the samples that survived; the
    quantiles run over the finite samples (degrees for the pitch, |·| for the final error), and
    the distance ratio over those whose reference moved at least 1 m (either way)."""
    stats = mc.summarize(_outcomes(), ["a", "b"])
    a, b = stats["a"], stats["b"]
    assert a["samples"] == 5 and a["survived"] == 2 and a["survival_rate"] == pytest.approx(0.4)
    assert a["survival_wilson95"] == list(mc.wilson_interval(2, 5))
    assert a["task_done"] == 1 and a["task_rate"] == pytest.approx(0.2)
    assert a["task_wilson95"] == list(mc.wilson_interval(1, 5))
    assert a["diverged"] == 2
    # the quantiles run over samples 0, 1 and 3: finite and not diverged (a fall counts)
    expected = {
        "max_abs_pitch_deg": np.degrees([0.1, 1.0, 0.3]),
        "max_slip_mps": [0.2, 0.4, 0.8],
        "tracking_rms_mps": [0.3, 0.1, 0.4],
        "abs_final_speed_error_mps": [0.1, 0.2, 0.4],
        "distance_ratio": [2.0 / 4.0, -3.0 / -2.0],
    }
    for key, values in expected.items():
        assert list(a[key]) == Q_KEYS, key
        for q in Q_KEYS:
            want = float(np.quantile(np.asarray(values, float), int(q[1:]) / 100))
            assert a[key][q] == pytest.approx(want, rel=1e-12), (key, q)
    assert a["max_abs_pitch_deg"]["q50"] == pytest.approx(math.degrees(0.3), rel=1e-12)
    assert a["abs_final_speed_error_mps"]["q50"] == pytest.approx(0.2, rel=1e-12)
    assert b["survived"] == 5 and b["survival_rate"] == 1.0 and b["task_rate"] == 1.0
    assert b["task_done"] == 5 and b["diverged"] == 0
    assert b["task_wilson95"] == list(mc.wilson_interval(5, 5))
    # ratios 1, 1, 0.75, 1.25 and 0.7 (a reference of exactly 1 m, backwards, is in)
    assert b["distance_ratio"]["q50"] == pytest.approx(1.0, rel=1e-12)
    assert b["distance_ratio"]["q05"] == pytest.approx(0.7 + 0.2 * 0.05, rel=1e-12)
    assert b["abs_final_speed_error_mps"]["q05"] == pytest.approx(0.02, rel=1e-12)  # of |e|
    assert b["abs_final_speed_error_mps"]["q95"] == pytest.approx(0.2, rel=1e-12)


def test_monte_carlo_summary_quantiles_and_empty_sets():
    """The quantiles asked for, named ``qNN``; none where no sample qualifies (every sample
    diverged, or no reference moved 1 m); a zero-sample study has no rates."""
    out = _outcomes()
    out["diverged"][:, 1] = 1.0
    out["ref_distance"][:, 0] = 0.5
    stats = mc.summarize(out, ["a", "b"], quantiles=(0.5, 0.1))
    assert list(stats["a"]["max_slip_mps"]) == ["q50", "q10"]
    assert stats["a"]["max_slip_mps"]["q50"] == pytest.approx(0.4, rel=1e-12)
    assert stats["a"]["max_slip_mps"]["q10"] == pytest.approx(float(np.quantile([0.2, 0.4, 0.8],
                                                                               0.1)), rel=1e-12)
    assert stats["a"]["distance_ratio"] == {"q50": None, "q10": None}
    b = stats["b"]
    assert b["survived"] == 0 and b["task_done"] == 0 and b["diverged"] == 5
    assert b["max_abs_pitch_deg"] == {"q50": None, "q10": None}
    empty = {k: np.zeros((0, 1)) for k in out}
    e = mc.summarize(empty, ["c"])["c"]
    assert e["samples"] == 0 and math.isnan(e["survival_rate"]) and math.isnan(e["task_rate"])
    assert e["survival_wilson95"] == [0.0, 1.0] and e["task_wilson95"] == [0.0, 1.0]
    assert e["tracking_rms_mps"]["q50"] is None


def test_monte_carlo_summary_computes_in_float64():
    """The float32 outcomes of a ``monte_carlo.py`` run (its default precision) are summarised
    in float64: the distance ratio of 1.1 m over 3.3 m is the float64 quotient of the two
    float32 numbers, not their float32 quotient (which differs in the 8th digit), and a
    quantile interpolates in float64."""
    out = {k: v[:, :1] for k, v in _outcomes().items()}
    out["distance"] = np.full((5, 1), 1.1, np.float32)
    out["ref_distance"] = np.full((5, 1), 3.3, np.float32)
    rms = np.float32([0.1, 0.2, 0.3, 0.4, 0.5])
    out["tracking_rms"] = rms[:, None]
    stats = mc.summarize(out, ["a"])["a"]
    want = float(np.float64(np.float32(1.1)) / np.float64(np.float32(3.3)))
    assert want != float(np.float32(1.1) / np.float32(3.3))
    assert stats["distance_ratio"]["q50"] == pytest.approx(want, rel=1e-15)
    good = rms[[0, 1, 3]]  # samples 2 and 4 diverged
    want = float(np.quantile(good.astype(np.float64), 0.05))
    assert want != float(np.quantile(good, 0.05))
    assert stats["tracking_rms_mps"]["q05"] == pytest.approx(want, rel=1e-15)
