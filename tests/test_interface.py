"""The controller interface: the paper's law through it bit for bit, user laws through every
study function, the worked LQR and residual controllers, and the errors before any jit."""

import ast
import pathlib
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control import interface
from twipjax.control.controller import (
    ControllerParams,
    as_controller,
    paper_controller,
    paper_law,
)
from twipjax.control.interface import (
    Controller,
    Reference,
    check_controller,
    load_controller,
    stack_params,
)
from twipjax.control.lqr import LQR_TRACTION, lqr_params, traction_gate, validate_lqr
from twipjax.control.residual import (
    FEATURES,
    RESIDUAL,
    residual_controller,
    residual_params,
    validate_residual,
)
from twipjax.dynamics import full, linear
from twipjax.dynamics.params import paper_robot
from twipjax.optimize import monte_carlo as mc
from twipjax.optimize import tuning as tu
from twipjax.scenarios import paper_scenario, stack

P = paper_robot()
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run(controller, scenario="acceleration", duration=4.0, temperature=None):
    data, _ = paper_scenario(scenario, P, duration=duration)
    return _simulate(controller, data, temperature)


@jax.jit
def _simulate_jit(controller, data):
    return sim.simulate("full", data.initial_state, data.reference, P, data.surface, controller)


def _simulate(controller, data, temperature=None):
    if temperature is None:
        return _simulate_jit(controller, data)
    return jax.jit(lambda c, d: sim.simulate("full", d.initial_state, d.reference, P, d.surface,
                                             c, temperature=temperature))(controller, data)


# -- the paper's law through the interface --------------------------------------------------

@pytest.mark.parametrize("mode", ["pid", "mtte", "proposed"])
def test_paper_law_through_the_interface_is_bit_identical(mode):
    params = paper_controller(mode, model=P)
    via_params = _run(params)
    via_law = _run(paper_law(params))
    for a, b in zip(jax.tree.leaves(via_params), jax.tree.leaves(via_law)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert paper_law(params).name == mode


def test_paper_law_temperature_comes_from_the_interface_argument():
    """A Controller runs at the ``temperature`` argument (default exact); a bare ControllerParams
    at its own ``params.temperature``."""
    warm = paper_controller("proposed", model=P, temperature=0.05)
    law, t = as_controller(warm)
    assert t == 0.05 and law.params is warm
    law, t = as_controller(paper_law(warm))
    assert t == 0.0
    exact = _run(paper_controller("proposed", model=P))
    # T = 0 is a compile-time constant here and a traced leaf there: the same law up to rounding
    np.testing.assert_allclose(np.asarray(_run(paper_law(warm)).torque),
                               np.asarray(exact.torque), rtol=0, atol=1e-8)
    smooth = _run(warm)
    np.testing.assert_allclose(np.asarray(_run(paper_law(warm), temperature=0.05).torque),
                               np.asarray(smooth.torque), rtol=0, atol=1e-8)
    assert not np.array_equal(np.asarray(smooth.torque), np.asarray(exact.torque))
    with pytest.raises(ValueError, match="Controller or ControllerParams"):
        as_controller({"gains": 1})


def test_monte_carlo_stacked_law_equals_stacked_params():
    dist = mc.Distributions()
    names = ["pid", "mtte", "proposed"]
    params = [paper_controller(n, model=P) for n in names]
    idx = jnp.arange(3)

    def run(controllers):
        return jax.jit(lambda i: mc.run_chunk(i, 5, dist, P, controllers, duration=1.5))(idx)

    _, legacy = run(stack(params))
    _, law = run(stack_params(paper_law(params[0]), params))
    for a, b in zip(jax.tree.leaves(legacy), jax.tree.leaves(law)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_stacked_periods_must_agree():
    params = [paper_controller("pid"), paper_controller("pid", dt=2e-3)]
    with pytest.raises(ValueError, match="different control periods"):
        paper_law(stack(params))


# -- a user controller written against the contract -----------------------------------------

class PDParams(tuple):
    pass


def pd_init(measurement, params):  # the two-argument form of init
    return jnp.zeros(())


def pd_step(state, measurement, reference, params, temperature):
    tau = params["k_theta"] * measurement.pitch + params["k_rate"] * measurement.pitch_rate
    return state + 1.0, jnp.stack([tau, tau]) / 2, {"tau": tau}


PD = Controller(init=pd_init, step=pd_step, params={"k_theta": 60.0, "k_rate": 8.0}, name="pd")


def _leaning(duration):
    """The acceleration scenario's floor, the robot at rest leaning 0.05 rad forward."""
    data, _ = paper_scenario("acceleration", P, duration=duration)
    return data._replace(initial_state=full.rolling_state(P, pitch=0.05, v=0.0))


def test_a_user_law_runs_balances_and_counts_its_periods():
    data = _leaning(1.0)
    traj = _simulate(PD, data)
    # the torque the plant got is the law's: τ = k_θ θ + k_θ̇ θ̇ from what it measured
    m = traj.measurement
    expected = 0.5 * (60.0 * np.asarray(m.pitch) + 8.0 * np.asarray(m.pitch_rate))
    np.testing.assert_allclose(np.asarray(traj.command)[:, 0], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(traj.torque)[:, 1],
                               np.clip(expected, -P.torque_max, P.torque_max), atol=1e-12)
    # a PD on pitch alone keeps the robot up over 1 s from a 0.05 rad lean
    assert not bool(traj.fallen[-1])
    assert float(np.max(np.abs(np.asarray(traj.pitch)))) < 0.08
    # info is the law's own pytree, logged per period
    assert set(traj.info) == {"tau"} and traj.info["tau"].shape == traj.t.shape
    # and the tuning loss reads its effort from info["tau"]: here a dict, so the command sum
    row = jax.tree.map(lambda x: x[3], traj)
    assert float(tu.total_torque(row)) == pytest.approx(float(np.sum(row.command)))


def test_a_user_law_vmaps_over_its_params_and_differentiates():
    data = _leaning(0.5)
    sets = [{"k_theta": 60.0, "k_rate": 8.0}, {"k_theta": 90.0, "k_rate": 12.0}]
    both = jax.vmap(lambda c: _simulate(c, data))(stack_params(PD, sets))
    for i, p in enumerate(sets):
        one = _simulate(PD.replace(params=p), data)
        # batched and single runs agree to rounding (vmap may reorder floating-point sums)
        np.testing.assert_allclose(np.asarray(both.pitch[i]), np.asarray(one.pitch), rtol=0,
                                   atol=1e-14)

    def loss(params):
        return jnp.mean(_simulate(PD.replace(params=params), data).pitch ** 2)

    g = jax.grad(loss)({"k_theta": 60.0, "k_rate": 8.0})
    eps = 1e-4
    fd = (loss({"k_theta": 60.0 + eps, "k_rate": 8.0})
          - loss({"k_theta": 60.0 - eps, "k_rate": 8.0})) / (2 * eps)
    assert float(g["k_theta"]) < 0  # a stiffer pitch loop leans less
    assert float(g["k_theta"]) == pytest.approx(float(fd), rel=1e-4)


def test_check_and_load_controller_errors():
    with pytest.raises(ValueError, match="expected a twipjax"):
        check_controller(paper_controller())
    with pytest.raises(ValueError, match="step must be callable"):
        check_controller(PD.replace(step=3))
    with pytest.raises(ValueError, match="dt must be > 0"):
        check_controller(PD.replace(dt=-1e-3))
    with pytest.raises(ValueError, match="dt must be a number"):
        check_controller(PD.replace(dt="fast"))
    with pytest.raises(ValueError, match=r"\['k_rate'\] must be finite"):
        check_controller(PD.replace(params={"k_theta": 1.0, "k_rate": float("nan")}))
    with pytest.raises(ValueError, match="not numeric"):
        check_controller(PD.replace(params={"k_theta": "x"}))
    with pytest.raises(ValueError, match="must be negative"):
        check_controller(paper_law(paper_controller()).replace(
            params=paper_controller()._replace(gains=np.array([1.0, -1, -1, -1]))))
    for spec, message in [("nonsense", "module:object"), ("no_such_module_xyz:X", "cannot import"),
                          ("twipjax.control.lqr:NOPE", "has no 'NOPE'"),
                          ("twipjax.control.lqr:DEFAULT_Q", "not a Controller")]:
        with pytest.raises(ValueError, match=message):
            load_controller(spec)
    assert load_controller("twipjax.control.lqr:LQR_TRACTION").name == "lqr_traction"
    assert load_controller("twipjax.control.residual:residual_controller").name == "residual_mlp"
    with pytest.raises(ValueError, match="differ in structure"):
        stack_params(PD, [{"a": 1.0}, {"b": 1.0}])
    with pytest.raises(ValueError, match="no parameter sets"):
        stack_params(PD, [])


def test_init_signature_detection():
    assert not interface.init_takes_wheel_rate(pd_init)
    assert interface.init_takes_wheel_rate(lambda m, p, w: 0)
    assert interface.init_takes_wheel_rate(lambda *a: 0)
    assert interface.init_takes_wheel_rate(paper_law().init)


def test_dynamics_never_imports_control():
    for path in (ROOT / "twipjax" / "dynamics").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert not node.module.startswith("twipjax.control"), (path.name, node.module)
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith("twipjax.control") for a in node.names), path


# -- the LQR example ------------------------------------------------------------------------

def test_lqi_design_solves_the_riccati_equation_and_stabilises():
    d = linear.lqi_design(P, (100.0, 2.25, 1.0, 0.0144), 0.01)
    a, b, p, k = d.a, d.b.reshape(4, 1), d.cost_to_go, d.gains
    q = np.diag([100.0, 2.25, 1.0, 0.0144])
    residual = a.T @ p + p @ a - p @ b @ b.T @ p / 0.01 + q
    assert np.max(np.abs(residual)) < 1e-6 * np.max(np.abs(p))
    assert np.all(np.linalg.eigvalsh(p) > 0)
    assert np.all(np.linalg.eigvals(a - b @ k.reshape(1, 4)).real < 0)
    # the baseline structure of eq. (3): every gain negative, Routh-Hurwitz stable there too
    paper_form = np.array([k[0], k[2], k[1], k[3]])  # [K_Pθ, K_Dθ, K_Pv, K_Iv]
    assert np.all(paper_form < 0)
    assert bool(linear.is_stabilizing(paper_form, P))
    np.testing.assert_allclose(k, [-128.6018, -16.7911, -16.6946, -1.2], atol=5e-4)
    # the augmented model is eq. (1) linearised: its θ̈ and V̇ rows are state_space's
    a4, b4 = linear.state_space(P)
    assert a[2, 0] == pytest.approx(float(a4[3, 1])) and a[1, 0] == pytest.approx(float(a4[2, 1]))
    assert b[1, 0] == pytest.approx(float(b4[2])) and b[2, 0] == pytest.approx(float(b4[3]))
    with pytest.raises(ValueError, match="4 positive"):
        linear.lqi_design(P, (1.0, 1.0, 1.0, 0.0), 0.01)
    with pytest.raises(ValueError, match="r must be > 0"):
        linear.lqi_design(P, (1.0, 1.0, 1.0, 1.0), 0.0)


def test_traction_gate_is_the_exact_ramp_at_zero_temperature():
    p = lqr_params()
    lam = jnp.array([0.0, 0.1, 0.15, 0.2, 0.3, 0.31, 2.0])
    np.testing.assert_allclose(np.asarray(traction_gate(lam, p, 0.0)),
                               [1.0, 1.0, 0.75, 0.5, 0.0, 0.0, 0.0], atol=1e-12)
    smooth = np.asarray(traction_gate(lam, p, 0.05))
    assert np.all(np.diff(smooth) <= 1e-12) and np.all((smooth >= 0) & (smooth <= 1))


def test_lqr_traction_survives_the_paper_scenarios_and_without_traction_falls():
    """With ideal sensors the LQR + traction law passes all four scenarios of §4; the same LQR
    with its traction layer switched off (λ* = 10³) falls on the acceleration ice, like the
    paper's PID."""
    for name in ("acceleration", "solo_wheel"):
        traj = _run(LQR_TRACTION, name, duration=6.0)
        assert not bool(traj.fallen[-1]), name
        assert float(np.min(np.asarray(traj.info.traction_gate))) < 0.8  # the layer acted
    off = LQR_TRACTION.replace(params=LQR_TRACTION.params._replace(slip_threshold=1e3))
    traj = _run(off, "acceleration", duration=6.0)
    assert bool(traj.fallen[-1])
    assert float(np.min(np.asarray(traj.info.traction_gate))) == 1.0


def test_lqr_validation():
    with pytest.raises(ValueError, match="'slip_width'"):
        validate_lqr(lqr_params()._replace(slip_width=0.0))
    with pytest.raises(ValueError, match="'gains'"):
        validate_lqr(lqr_params()._replace(gains=np.zeros(3)))
    with pytest.raises(ValueError, match="'yaw_gains'"):
        validate_lqr(lqr_params()._replace(yaw_gains=np.array([-1.0, 0.0])))
    with pytest.raises(ValueError, match="must be finite"):
        validate_lqr(lqr_params()._replace(dt=float("nan")))
    with pytest.raises(ValueError, match="expected LQRParams"):
        validate_lqr(paper_controller())
    u = LQR_TRACTION.unconstrain(LQR_TRACTION.params)
    back = LQR_TRACTION.constrain(u, LQR_TRACTION.params)
    assert float(back.slip_threshold) == pytest.approx(0.1)
    assert float(back.slip_width) == pytest.approx(0.2)
    np.testing.assert_allclose(np.asarray(back.gains), LQR_TRACTION.params.gains, rtol=1e-12)
    moved = LQR_TRACTION.constrain(u._replace(log_neg_gains=u.log_neg_gains + 1.0),
                                   LQR_TRACTION.params)
    np.testing.assert_allclose(np.asarray(moved.gains), np.e * LQR_TRACTION.params.gains,
                               rtol=1e-12)
    wider = LQR_TRACTION.constrain(u._replace(log_slip_threshold=jnp.log(0.3),
                                              log_slip_width=jnp.log(0.05)), LQR_TRACTION.params)
    assert float(wider.slip_threshold) == pytest.approx(0.3)
    assert float(wider.slip_width) == pytest.approx(0.05)
    with pytest.raises(ValueError, match=r"got \[-1.0, 0.0\]"):
        validate_lqr(lqr_params()._replace(yaw_gains=np.array([-1.0, 0.0])))


# -- the residual example -------------------------------------------------------------------

def test_residual_starts_as_the_paper_law_exactly_and_acts_once_trained():
    paper = _run(paper_controller("proposed", model=P), duration=3.0)
    res = _run(residual_controller(residual_params(paper_controller("proposed", model=P))),
               duration=3.0)
    np.testing.assert_array_equal(np.asarray(res.torque), np.asarray(paper.torque))
    np.testing.assert_array_equal(np.asarray(res.info.residual), 0.0)
    assert res.info.features.shape[-1] == len(FEATURES)
    # the features are the paper law's own signals, normalised
    scale = np.asarray(RESIDUAL.params.feature_scale)
    np.testing.assert_allclose(np.asarray(res.info.features[:, 0]) / scale[0],
                               np.asarray(res.measurement.pitch), atol=1e-15)
    np.testing.assert_allclose(np.asarray(res.info.features[:, 7]) / scale[7],
                               np.asarray(paper.info.tau), atol=1e-12)
    p = RESIDUAL.params
    active = p._replace(mlp=p.mlp._replace(b2=np.asarray(0.5)))
    moved = _run(RESIDUAL.replace(params=active), duration=3.0)
    np.testing.assert_allclose(np.asarray(moved.info.tau) - np.asarray(moved.info.paper.tau),
                               0.5, atol=1e-12)


def test_residual_parameter_count_validation_and_tuning_gradient():
    p = residual_params(hidden=32)
    n = sum(np.size(x) for x in jax.tree.leaves(p.mlp))
    assert n == (len(FEATURES) + 2) * 32 + 1 == 321
    with pytest.raises(ValueError, match="hidden must be a positive integer"):
        residual_params(hidden=0)
    with pytest.raises(ValueError, match="'mlp.w1'"):
        validate_residual(p._replace(mlp=p.mlp._replace(w1=np.zeros((32, 3)))))
    with pytest.raises(ValueError, match="'output_scale'"):
        validate_residual(p._replace(output_scale=-1.0))
    with pytest.raises(ValueError, match="must be finite"):
        validate_residual(p._replace(feature_scale=np.full(len(FEATURES), np.nan)))
    # the tuning loss through the Controller interface: at the start the residual's loss is the
    # paper's exactly, and the gradient reaches the output layer
    dist = mc.Distributions()
    base = paper_controller("proposed", model=P)
    args = (jnp.arange(2), 0, dist, P, 300, 300, 0.05, 0.01)
    law = paper_law(base)
    paper_loss = tu.batch_loss(law.unconstrain(law.params), args[0], law, *args[1:])
    u = RESIDUAL.unconstrain(RESIDUAL.params)
    loss, grads, dropped = tu.batch_value_and_grad(u, args[0], RESIDUAL, *args[1:])
    assert float(loss) == pytest.approx(float(paper_loss), rel=1e-12)
    assert int(dropped) == 0
    assert float(jnp.max(jnp.abs(grads.b2))) > 0 and float(jnp.max(jnp.abs(grads.w2))) > 0
    assert np.all(np.isfinite(np.asarray(grads.w1)))


def test_a_user_module_loads_by_name(tmp_path, monkeypatch):
    (tmp_path / "my_law.py").write_text(textwrap.dedent("""
        import jax.numpy as jnp
        from twipjax.control.interface import Controller

        def init(measurement, params):
            return jnp.zeros(())

        def step(state, measurement, reference, params, temperature):
            tau = params * measurement.pitch
            return state, jnp.stack([tau, tau]), {}

        LAW = Controller(init=init, step=step, params=50.0, name="mine")
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    law = load_controller("my_law:LAW")
    assert law.name == "mine" and law.dt == 1e-3
    sys.modules.pop("my_law", None)


def test_reference_is_the_one_set_point_type():
    from twipjax import scenarios
    from twipjax.control import controller as c

    assert c.Reference is Reference and scenarios.Reference is Reference
    assert isinstance(paper_controller(), ControllerParams)


def test_lqr_params_design_at_the_given_robot_and_defaults():
    light = paper_robot(m_body=12.0)
    p = lqr_params(light, q=(50.0, 2.0, 1.0, 0.02), r=0.05)
    d = linear.lqi_design(light, (50.0, 2.0, 1.0, 0.02), 0.05)
    np.testing.assert_allclose(p.gains, d.gains, rtol=1e-12)
    assert not np.allclose(p.gains, lqr_params().gains)
    assert p.wheel_radius == light.r and p.imu_offset == light.l_imu
    assert p.torque_max == light.torque_max and p.dt == 1e-3
    q = lqr_params()
    assert (q.slip_threshold, q.slip_width, q.velocity_time_constant) == (0.1, 0.2, 0.5)
    assert lqr_params(slip_threshold=0.3).slip_threshold == 0.3
    # zero yaw gains and no encoder wrap are valid; integer input becomes float
    ok = validate_lqr(q._replace(yaw_gains=np.zeros(2), encoder_period=0.0,
                                 gains=np.array([1, 2, 3, 4])))
    assert ok.gains.dtype == np.float64 and ok.encoder_period == 0.0
    with pytest.raises(ValueError, match=r"got ControllerParams"):
        validate_lqr(paper_controller())
    with pytest.raises(ValueError, match=r"expected shape \(4,\), got \(3,\)"):
        validate_lqr(q._replace(gains=np.zeros(3)))
    with pytest.raises(ValueError, match=r"'encoder_period': must be a scalar >= 0, got -1.0"):
        validate_lqr(q._replace(encoder_period=-1.0))
    with pytest.raises(ValueError, match=r"'dt': must be a scalar > 0"):
        validate_lqr(q._replace(dt=np.array([1e-3, 1e-3])))


def test_the_adversary_attacks_a_user_law():
    """The adversary's smooth fall objective runs any Controller: for the LQR + traction law on
    the acceleration ice its gradient matches a central difference, and the exact summary of
    the patch is upright."""
    from twipjax.optimize import adversary as adv

    box = adv.SurfaceBox(mu_k=(0.05, 0.6))
    z = adv.from_params(adv.SurfaceParams(jnp.asarray(1.0), jnp.asarray(3.0),
                                          jnp.asarray(0.13)), box)
    objective = jax.jit(lambda z: adv.fall_objective(z, box, "acceleration", LQR_TRACTION, P,
                                                     4500))
    value, grad = jax.jit(jax.value_and_grad(
        lambda z: adv.fall_objective(z, box, "acceleration", LQR_TRACTION, P, 4500)))(z)
    assert np.all(np.isfinite(np.asarray(grad))) and float(value) > 0
    eps = 1e-3
    fd = (float(objective(z.at[2].add(eps))) - float(objective(z.at[2].add(-eps)))) / (2 * eps)
    assert float(grad[2]) == pytest.approx(fd, rel=0.05), (grad, fd)  # z[2]: μ_k's logit
    p = adv.to_params(z, box)
    summary = adv.exact_summary(p, box, "acceleration", LQR_TRACTION, P, 4500)
    assert not bool(summary.fell)
    assert 0 < float(np.degrees(summary.max_abs_pitch)) < 50
