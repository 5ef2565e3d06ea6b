"""The single-precision C build (``-DTWIP_REAL=float``) against the double one.

* On recorded realistic-sensor runs the float build's torques stay within 3.9e-4 N·m (2.6e-5 of
  the run's largest torque) of the double build's (measured; asserted with a 5x margin), with the
  same faults at the same periods.
* In closed loop with the JAX plant and sensors (``tests/c_closed_loop.py``) the paper grid and
  the realistic matrix give the same outcomes through the float build as through the double one,
  and those are the JAX closed loop's (``experiments/results/reproduce_paper/outcomes.json``).
* Encoder angles are double in every build, so a non-wrapping encoder far from zero gives the
  torques it gives near zero; a float32 angle would not (its increments round to 1/256 rad at
  10⁵ rad).
"""

import json
import math
from pathlib import Path

import c_harness
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from c_closed_loop import run_closed_loops

from twipjax import sim
from twipjax.control.controller import controller_step, paper_controller
from twipjax.control.frozen import config_from_params
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import realistic_sensors
from twipjax.optimize import reproduce
from twipjax.scenarios import paper_scenario

pytestmark = pytest.mark.slow

P = paper_robot()
ROOT = Path(__file__).resolve().parents[1]
OUTCOMES = ROOT / "experiments" / "results" / "reproduce_paper" / "outcomes.json"
FLOAT_ATOL = 2e-3  # N·m: float vs double torques on realistic-sensor runs (measured 3.9e-4)
FLOAT_RTOL = 1e-3  # of the run's largest torque (measured 2.6e-5)


@pytest.fixture(autouse=True, scope="module")
def _x64():
    jax.config.update("jax_enable_x64", True)


def test_external_loop_driven_by_the_jax_controller_is_simulate():
    """``sim.external_loop`` is ``simulate`` with the controller taken out: driven by the JAX
    controller it gives the same trajectory, bit for bit (realistic sensors, full plant)."""
    data, _ = paper_scenario("acceleration", P, duration=0.4)
    ctrl = paper_controller("proposed")
    sens, key = realistic_sensors(), jax.random.PRNGKey(2)

    @jax.jit
    def external():
        lp = sim.external_loop("full", data.initial_state, P, data.surface, ctrl, sens, key)

        def body(carry, inputs):
            k, ref = inputs
            torques, c, _ = controller_step(carry[1], lp.observe(carry), ref, ctrl)
            carry, kin, fallen = lp.advance((carry[0], c, *carry[2:]), torques, k)
            return carry, (kin, fallen)

        n = data.reference.v_ref.shape[0]
        return jax.lax.scan(body, lp.carry0, (jnp.arange(n), data.reference))[1]

    kin, fallen = external()
    traj = jax.jit(lambda: sim.simulate("full", data.initial_state, data.reference, P,
                                        data.surface, ctrl, sens, key))()
    for name in ("x", "y", "yaw", "v", "pitch", "yaw_rate", "wheel_rate"):
        np.testing.assert_array_equal(np.asarray(getattr(kin, name)), np.asarray(getattr(traj, name)),
                                      err_msg=name)
    np.testing.assert_array_equal(np.asarray(kin.wheel_torque), np.asarray(traj.torque))
    n = data.reference.v_ref.shape[0]
    assert np.shape(traj.normal_force) == (n,) and np.all(np.asarray(traj.normal_force) > 0)  # on the floor
    np.testing.assert_array_equal(np.asarray(fallen), np.asarray(traj.fallen))
    # wheel_rate0, for the outside controller's reset, is what the JAX controller starts from
    lp = sim.external_loop("full", data.initial_state, P, data.surface, ctrl, sens, key)
    assert np.shape(lp.wheel_rate0) == (2,)
    np.testing.assert_array_equal(np.asarray(lp.wheel_rate0), np.asarray(lp.carry0[1].wheel_rate))


def test_a_non_finite_plant_state_stops_the_loop():
    """A plant state that is not finite stops the closed loop at once and for good: every period
    reads fallen and diverged (``simulate`` and ``external_loop`` share the stop logic)."""
    from twipjax.control.controller import Reference
    from twipjax.dynamics import longitudinal as lon
    from twipjax.dynamics.surface import make_surface

    ref = Reference(jnp.zeros(5), jnp.zeros(5))
    traj = jax.jit(lambda: sim.simulate("longitudinal", lon.rolling_state(P, pitch=jnp.nan), ref, P,
                                        make_surface(), paper_controller("pid")))()
    assert np.all(np.asarray(traj.diverged)) and np.all(np.asarray(traj.fallen))


def _inputs(traj):
    m = jax.tree.map(np.asarray, traj.measurement)
    return np.column_stack([np.asarray(traj.v_ref), np.asarray(traj.yaw_rate_ref), m.encoder[:, 0],
                            m.encoder[:, 1], m.pitch, m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0],
                            m.imu_acc[:, 1], m.motor_torque[:, 0], m.motor_torque[:, 1]])


def test_float_build_agrees_with_double_on_realistic_sensor_runs(tmp_path):
    """Recorded realistic-sensor runs (paper acceleration and deceleration ice, every mode, up to
    each fall) replayed through both builds: the same faults at the same periods, and until the
    first one torques within FLOAT_ATOL N·m and FLOAT_RTOL of the run's largest torque."""
    worst_abs = worst_rel = 0.0
    for scenario in ("acceleration", "deceleration"):
        data, _ = paper_scenario(scenario, P)
        run = jax.jit(lambda c: sim.simulate("full", data.initial_state, data.reference, P,
                                             data.surface, c, realistic_sensors(),
                                             jax.random.PRNGKey(5)))
        for mode in ("pid", "mtte", "proposed"):
            ctrl = paper_controller(mode)
            traj = run(ctrl)
            fell = np.asarray(traj.fallen)
            n = int(np.argmax(fell)) if fell.any() else len(fell)
            inputs = _inputs(traj)[:n]
            rates = np.asarray(data.initial_state.qd[5:7])
            cfg = config_from_params(ctrl)
            d, fd = c_harness.run_c(cfg, inputs, rates, tmp_path / f"{scenario}_{mode}_d")
            f, ff = c_harness.run_c(cfg, inputs, rates, tmp_path / f"{scenario}_{mode}_f",
                                    real="float")
            np.testing.assert_array_equal(ff, fd)  # the same faults at the same periods
            m = int(np.argmax(fd != 0)) if fd.any() else n  # pid's runaway spin trips fault 3
            assert m > 3000
            worst_abs = max(worst_abs, float(np.abs(f[:m] - d[:m]).max()))
            worst_rel = max(worst_rel, float(np.abs(f[:m] - d[:m]).max() / np.abs(d[:m]).max()))
    print(f'float vs double: max {worst_abs:.3g} N·m, {worst_rel:.3g} of the largest torque')
    assert 0.0 < worst_abs <= FLOAT_ATOL and worst_rel <= FLOAT_RTOL, (worst_abs, worst_rel)


def test_paper_grid_and_realistic_matrix_through_the_float_build(tmp_path):
    """Closed loops through the C runtime, both builds side by side: the paper grid (ideal
    sensors) falls where the JAX closed loop falls, within 10 ms, and the realistic matrix (32
    seeded trials per cell, gated attitude filter) gives every run the same outcome in float as
    in double, and the survival counts of ``outcomes.json`` in both."""
    doc = json.loads(OUTCOMES.read_text())
    cases, data, ctrl = reproduce.grid(P)
    n = len(cases)
    both = lambda x: jnp.concatenate([x, x])  # noqa: E731
    reals = ["double"] * n + ["float"] * n
    keys = jnp.stack([jax.random.PRNGKey(0)] * 2 * n)
    from twipjax.dynamics.sensors import IDEAL_SENSORS

    fell, period, _ = run_closed_loops(P, jax.tree.map(both, data), jax.tree.map(both, ctrl), keys,
                                       IDEAL_SENSORS, tmp_path / "grid", reals)
    jax_runs = {(r["scenario"], r["controller"]): r for r in doc["results"]}
    for i, case in enumerate(cases):
        r = jax_runs[case]
        for j in (i, i + n):
            assert bool(fell[j]) == r["fell"], (case, reals[j])
            if r["fell"]:
                assert abs((period[j] + 1) * 1e-3 - r["fall_time_s"]) <= 0.010, (case, period[j])

    trials = doc["configuration"]["realistic_trials"]
    rep = lambda x: jnp.repeat(x, trials, axis=0)  # noqa: E731
    d, c = jax.tree.map(rep, data), jax.tree.map(rep, ctrl)
    trial_keys = jax.vmap(lambda j: jax.random.fold_in(jax.random.PRNGKey(doc["configuration"][
        "realistic_seed"]), j))(jnp.arange(trials))
    keys = jnp.tile(trial_keys, (2 * n, 1))
    runs = n * trials
    fell, _, _ = run_closed_loops(P, jax.tree.map(both, d), jax.tree.map(both, c), keys,
                                  realistic_sensors(), tmp_path / "realistic",
                                  ["double"] * runs + ["float"] * runs)
    np.testing.assert_array_equal(fell[runs:], fell[:runs])  # run by run, float as double
    survived = {(cell["scenario"], cell["controller"]): cell["survived"] for cell in doc["realistic"]}
    for i, case in enumerate(cases):
        assert int((~fell[i * trials:(i + 1) * trials]).sum()) == survived[case], case


def test_encoder_angles_stay_exact_far_from_zero_in_the_float_build(tmp_path):
    """A non-wrapping encoder (``encoder_period`` 0) 10⁵ rad from zero (about 16 000
    revolutions): the float build's torques equal its torques near zero, because the angles and
    their increments are double in every build. A float32 angle would round each 1 ms increment
    to a multiple of 2⁻⁷ rad = 7.8e-3 rad there, against increments of 1e-2 rad."""
    n, speed = 400, 10.0
    t = np.arange(n) * 1e-3
    pitch = 0.02 * np.sin(2 * np.pi * 1.5 * t)
    pitch_rate = 0.02 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
    rel = speed * t - pitch
    cfg = config_from_params(paper_controller("proposed", encoder_period=0.0))
    out = {}
    for offset in (0.0, 1e5):
        enc = rel + offset
        rows = np.column_stack([np.full(n, 1.5), np.zeros(n), enc, enc, pitch, pitch_rate,
                                np.zeros(n), np.zeros(n), np.full(n, -P.g), np.zeros(n),
                                np.zeros(n)])
        for real in ("double", "float"):
            torques, faults = c_harness.run_c(cfg, rows, (speed, speed),
                                              tmp_path / f"{real}_{offset:g}", real=real)
            assert not faults.any()
            out[(real, offset)] = torques
    # double increments at 1e5 rad carry 1e-11 rad of rounding: 1e-8 rad/s in ω
    assert np.abs(out[("double", 1e5)] - out[("double", 0.0)]).max() < 1e-4
    # float: the same agreement far from zero as near it, within float's own rounding
    assert np.abs(out[("float", 1e5)] - out[("float", 0.0)]).max() < 1e-3
    assert np.abs(out[("float", 0.0)] - out[("double", 0.0)]).max() < FLOAT_ATOL
    # what a float32 angle would do: increments quantised to 2⁻⁷ rad, a 22 % error in ω here
    a = np.float32(1e5)
    step = float(np.float32(a + np.float32(speed * 1e-3)) - a)
    assert math.isclose(step, 2.0**-7, rel_tol=1e-9)  # 0.0078 rad for a true 0.0100


def test_the_contact_smoothing_reaches_the_plant():
    """``simulate``'s ``smoothing`` is the plant's contact model: rolling onto an ice patch, a
    smoothed stick/slip gate and patch edge give another trajectory than the exact contact."""
    from twipjax.control.controller import Reference
    from twipjax.dynamics import longitudinal as lon
    from twipjax.dynamics.friction import EXACT_CONTACT, ContactSmoothing
    from twipjax.dynamics.surface import Patch, make_surface

    steps = 300
    ref = Reference(jnp.where(jnp.arange(steps) < 100, 1.0, 2.0), jnp.zeros(steps))
    ice = make_surface([Patch(0.3, 6.3, 0.16, 0.08)])
    run = jax.jit(lambda s: sim.simulate("longitudinal", lon.rolling_state(P, v=1.0), ref, P, ice,
                                         paper_controller("pid"), smoothing=s))
    exact = np.asarray(run(EXACT_CONTACT).pitch)
    smooth = np.asarray(run(ContactSmoothing(friction=0.1, terrain=0.05)).pitch)
    assert np.all(np.isfinite(smooth)) and np.max(np.abs(smooth - exact)) > 1e-6
