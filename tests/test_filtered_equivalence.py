"""The estimator low-pass (``filter_time_constant > 0``) in the three control-law implementations
(JAX, the Python runtime and the C header), ``params_from_frozen``, and every shipped frozen file."""

from pathlib import Path

import c_harness
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import (
    ControllerParams,
    Reference,
    SwitchingParams,
    paper_controller,
    params_from_frozen,
)
from twipjax.control.frozen import FrozenController, config_from_params
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import realistic_sensors
from twipjax.dynamics.surface import ICE, Patch, make_surface
from twipjax.scenarios import stack

P = paper_robot()
ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "experiments" / "frozen_variants").glob("*.json")) + sorted(
    (ROOT / "experiments" / "frozen_tuned").glob("*.json"))
# JAX vs the Python runtime vs C, float64, on recorded measurement sequences: about 10x the
# largest measured difference (see each test); the relative part is for torques of several N·m
TORQUE_ATOL = 1e-13  # N·m
TORQUE_RTOL = 1e-12
SHIPPED_ATOL = 2e-12  # N·m: the shipped files hold float32-rounded constants (measured 2.2e-13)
FILTERED = {
    "proposed, tau_f 10 ms": paper_controller("proposed", filter_time_constant=0.01),
    "mtte, tau_f 5 ms": paper_controller("mtte", filter_time_constant=0.005),
    "proposed, tau_f 20 ms, hysteresis": paper_controller(
        "proposed", filter_time_constant=0.02, switching=SwitchingParams(release_ratio=0.5)),
}
ICE_RUN = make_surface([Patch(0.3, 6.3, *ICE)])


def as_inputs(traj, i):
    m = jax.tree.map(lambda x: np.asarray(x[i]), traj.measurement)
    fell = np.asarray(traj.fallen[i])
    n = int(np.argmax(fell)) if fell.any() else len(fell)  # up to the fall
    return np.column_stack([
        np.asarray(traj.v_ref[i]), np.asarray(traj.yaw_rate_ref[i]), m.encoder[:, 0],
        m.encoder[:, 1], m.pitch, m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0], m.imu_acc[:, 1],
        m.motor_torque[:, 0], m.motor_torque[:, 1]])[:n], np.asarray(traj.torque[i])[:n]


def run_python(config, inputs, rates=(0.0, 0.0)):
    ctrl = FrozenController(config)
    ctrl.reset(*rates)
    torques, limiter = [], []
    for row in inputs:
        torques.append(ctrl.step(*row))
        assert ctrl.last_info["fault"] is None
        limiter.append(ctrl.last_info["limiter"])
    return np.array(torques), np.array(limiter)


def closed_loop(ctrls, steps):
    """Longitudinal closed loop, realistic sensors, on a long ice patch through the reference step
    at 3 s (the acceleration profile), one run per stacked controller."""
    ref = Reference(jnp.where(jnp.arange(steps) < 3000, 1.0, 2.0), jnp.zeros(steps))
    # the simple (ungated) attitude filter: the sequences the tolerances above were measured on
    # (the estimate is upstream of the controller; the gate changes the sequence, not the law)
    sensors = realistic_sensors()._replace(attitude_accel_gate=0.0)
    return jax.jit(jax.vmap(lambda c: sim.simulate("longitudinal", lon.rolling_state(P), ref, P,
                                                   ICE_RUN, c, sensors, jax.random.PRNGKey(3))))(
        stack(ctrls))


@pytest.fixture(scope="module")
def runs():
    """One compiled closed loop for every law of this module: the filtered laws, the unfiltered
    paper law, then every shipped frozen file (``params_from_frozen``)."""
    configs = [FrozenController.load(path).config for path in SHIPPED]
    ctrls = [*FILTERED.values(), paper_controller("proposed")] + [params_from_frozen(c)
                                                                   for c in configs]
    return closed_loop(ctrls, 4000), configs


@pytest.fixture(scope="module")
def filtered_runs(runs):
    return runs[0]


def test_filter_changes_the_law(filtered_runs):
    """The low-pass really acts: the same run unfiltered gives other torques and a noisier η."""
    filtered = jax.tree.map(lambda x: x[0], filtered_runs)
    unfiltered = jax.tree.map(lambda x: x[len(FILTERED)], filtered_runs)
    eta_f = np.asarray(filtered.info.eta)[:2500]  # on the ice, before the step
    eta_u = np.asarray(unfiltered.info.eta)[:2500]
    assert np.std(np.diff(eta_f, axis=0)) < 0.2 * np.std(np.diff(eta_u, axis=0))
    assert np.max(np.abs(np.asarray(filtered.torque) - np.asarray(unfiltered.torque))) > 0.1


def test_filtered_law_jax_python_and_c_agree(filtered_runs, tmp_path):
    """Measured: JAX vs Python <= 6.7e-15 N·m, C vs Python bit-equal."""
    python = {}
    for i, (name, ctrl) in enumerate(FILTERED.items()):
        inputs, jax_torques = as_inputs(filtered_runs, i)
        assert len(inputs) > 3500, name
        config = FrozenController.from_dict(config_from_params(ctrl).to_dict()).config  # via JSON
        assert config.filter_time_constant == ctrl.filter_time_constant
        torques, limiter = run_python(config, inputs)
        np.testing.assert_allclose(torques, jax_torques, rtol=TORQUE_RTOL, atol=TORQUE_ATOL,
                                   err_msg=name)
        if ctrl.mode == 2:  # the proposed limit engaged with the filtered indicator
            engaged = np.asarray(filtered_runs.info.limiter[i])[:len(inputs)]
            assert engaged.max() == 1.0, name
            np.testing.assert_array_equal(limiter, engaged, err_msg=name)
        python[name] = config, inputs, torques
    for name, (config, inputs, torques) in python.items():
        c_torques, faults = c_harness.run_c(config, inputs, (0.0, 0.0), tmp_path / str(hash(name)))
        assert not faults.any(), name
        np.testing.assert_allclose(c_torques, torques, rtol=TORQUE_RTOL, atol=TORQUE_ATOL,
                                   err_msg=name)


@pytest.mark.parametrize("ctrl", [paper_controller("pid"), *FILTERED.values(),
                                  paper_controller("proposed", switching=SwitchingParams(
                                      blend_width=0.05, friction_gain=0.2, demand_gain=0.1,
                                      indicator_time_constant=0.003, friction_time_constant=0.02),
                                      eta_threshold=0.07, alpha=0.8, mtt_slew_rate=150.0,
                                      wheel_rate_source="pitch_difference", encoder_period=0.0)])
def test_params_from_frozen_inverts_config_from_params(ctrl):
    back = params_from_frozen(FrozenController.from_dict(config_from_params(ctrl).to_dict()).config,
                              model=P)
    for field in ControllerParams._fields:
        if field == "model":
            continue
        got, want = getattr(back, field), getattr(ctrl, field)
        if field == "switching":
            assert got == want
        else:
            np.testing.assert_array_equal(got, want, err_msg=field)
    assert back.model == P  # the frozen estimator constants and limit are the robot's own


def test_params_from_frozen_takes_the_files_constants():
    """A frozen file's estimator constants and torque limit override the model it is given."""
    other = P._replace(J_wheel=0.03, r=0.15, torque_max=12.0, I_pitch=0.5)
    config = config_from_params(paper_controller("proposed", model=other))
    back = params_from_frozen(config)  # onto the paper robot
    assert (back.model.J_wheel, back.model.r, back.model.torque_max) == (0.03, 0.15, 12.0)
    assert back.model.I_pitch == P.I_pitch  # not in a frozen file: the given model's


def shipped_expectations(name, config):
    """What each shipped file's name promises of its law."""
    sw = config.switching
    if name == "hysteresis":
        assert 0 < sw["release_ratio"] < 1
    elif name == "filtered":
        assert sw["indicator_time_constant"] > 0
    elif name == "blend":
        assert sw["blend_width"] > 0
    elif name == "adaptive":
        assert sw["friction_gain"] > 0 or sw["demand_gain"] > 0
    elif name == "plain":
        assert sw["release_ratio"] == 1 and sw["blend_width"] == 0
        assert sw["indicator_time_constant"] == 0
        assert sw["friction_gain"] == 0 and sw["demand_gain"] == 0


def test_every_shipped_frozen_file_loads_and_runs_as_in_jax(runs):
    """Each ``experiments/frozen_variants/*.json`` and ``frozen_tuned/*.json``: loads, is the law
    its name says, and the Python runtime reproduces the JAX law of ``params_from_frozen`` on the
    4 s closed loop on ice with realistic sensors. Measured: <= 2.2e-13 N·m."""
    assert len(SHIPPED) >= 6, SHIPPED
    traj, configs = runs
    for path, config in zip(SHIPPED, configs):
        assert config.mode == "proposed", path.name
        shipped_expectations(path.stem, config)
    for i, (path, config) in enumerate(zip(SHIPPED, configs)):
        inputs, jax_torques = as_inputs(traj, len(FILTERED) + 1 + i)
        # up to the fall, through the reference step at 3 s (adaptive.json falls at 3.53 s here)
        assert len(inputs) > 3000, path.name
        torques, _ = run_python(config, inputs)
        np.testing.assert_allclose(torques, jax_torques, rtol=TORQUE_RTOL, atol=SHIPPED_ATOL,
                                   err_msg=path.name)
