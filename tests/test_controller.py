import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import (
    MODES,
    Reference,
    controller_step,
    init_state,
    limiter_gate,
    paper_controller,
    switching_limiter,
    validate_controller,
)
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.friction import ContactSmoothing
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import ideal_measurement
from twipjax.dynamics.surface import ICE, Patch, make_surface
from twipjax.scenarios import paper_scenario, stack

P = paper_robot()


def run_modes(controllers, scenario="acceleration", duration=4.5, surface=None):
    data, _ = paper_scenario(scenario, P, duration=duration)
    if surface is not None:
        data = data._replace(surface=surface)
    ctrl = stack(controllers)

    @jax.jit
    def go(c):
        return jax.vmap(lambda c: sim.simulate("full", data.initial_state, data.reference, P,
                                               data.surface, c))(c)

    return go(ctrl)


@pytest.fixture(scope="module")
def ice_runs():
    """pid, mtte and proposed on the paper's acceleration scenario (on ice through the step)."""
    return run_modes([paper_controller(m) for m in MODES])


def test_no_slip_proposed_is_exactly_pid():
    traj = run_modes([paper_controller("pid"), paper_controller("proposed")],
                     surface=make_surface())
    assert float(jnp.max(traj.info.eta[1])) < 0.1 * 1e-3  # far below η* on the floor
    assert not bool(jnp.any(traj.fallen))
    np.testing.assert_array_equal(traj.torque[0], traj.torque[1])
    assert float(jnp.max(traj.v[1])) > 1.5  # it did accelerate through the 2 m/s step


def test_ice_outcomes_and_info(ice_runs):
    pid, mtte, proposed = (jax.tree.map(lambda x, i=i: x[i], ice_runs) for i in range(3))
    assert bool(pid.fallen[-1]) and not bool(proposed.fallen[-1])
    assert float(jnp.max(proposed.info.limiter)) == 1.0  # the switch engaged on the ice
    assert float(jnp.max(proposed.info.eta)) > 0.1
    assert float(jnp.max(mtte.info.limiter)) == 1.0 and float(jnp.min(mtte.info.limiter)) == 1.0
    # the proposed law: pitch input unchanged, velocity input inside ±(|τ̂_max| + ρ dt) when engaged
    on = proposed.info.limiter > 0.5
    bound = jnp.abs(proposed.info.tau_max) + 200.0 * 1e-3
    assert bool(jnp.all(jnp.where(on, jnp.abs(proposed.info.u_vel) <= bound + 1e-12, True)))
    np.testing.assert_allclose(proposed.info.tau, proposed.info.u_pitch + proposed.info.u_vel)


def test_free_spin_eta_rises_to_one():
    """μ = 0 and the torque J_W ω̇_max on each wheel: ω̇ = ω̇_max, so η -> |V̇ − r ω̇_max| / (r ω̇_max)."""
    frictionless = make_surface(floor=(0.0, 0.0))
    c = paper_controller("proposed")
    s = lon.rolling_state(P)
    torque = jnp.full(2, P.J_wheel * P.wheel_acc_max)
    kin = lon.kinematics(s, s, jnp.zeros(2), 1.0, P)
    ctrl = init_state(ideal_measurement(kin, P), c)
    etas, expect = [], []
    step = jax.jit(lon.step_with_contact)
    cstep = jax.jit(controller_step)
    for _ in range(30):
        new, info = step(s, torque, P, frictionless)
        kin = lon.kinematics(s, new, torque, info.normal_force, P)
        _, ctrl, cinfo = cstep(ctrl, ideal_measurement(kin, P), Reference(0.0, 0.0), c)
        etas.append(float(cinfo.eta[0]))
        expect.append(abs(float(kin.chassis_acc) - P.r * P.wheel_acc_max) / (P.r * P.wheel_acc_max))
        s = new
    np.testing.assert_allclose(etas, expect, rtol=1e-9)
    # not exactly 1: the reaction torque tips the body back, which pushes the frictionless axle
    # forward (V̇ > 0), so η = 1 − V̇ / (r ω̇_max)
    assert all(0.8 < e < 1.0 for e in etas)  # from 0 at rest to ~0.88 in the first period


def test_alpha_to_zero_removes_the_limit():
    base = paper_controller("proposed")
    traj = run_modes([paper_controller("pid"), base._replace(alpha=1e-12), base])
    np.testing.assert_allclose(traj.torque[1], traj.torque[0], rtol=0, atol=1e-9)
    assert float(jnp.max(jnp.abs(traj.torque[2] - traj.torque[0]))) > 1.0


def plain_limiter(u_pitch, u_vel, eta, tau_max, params):
    """The plain switch on recorded signals: its gate needs no memory."""
    switch = limiter_gate(jnp.max(eta), params.eta_threshold, 0.0, params.switching,
                          params.temperature)
    return switching_limiter(u_pitch, u_vel, switch, tau_max, params)


def _recorded(ice_runs):
    proposed = jax.tree.map(lambda x: x[2], ice_runs)
    i = proposed.info
    return i.u_pitch, i.u_vel_command, i.eta, i.tau_max


def test_relaxation_converges_to_exact_law(ice_runs):
    u_p, u_v, eta, tau_max = _recorded(ice_runs)
    c = paper_controller("proposed")
    limiter = jax.jit(jax.vmap(lambda a, b, e, m, c: plain_limiter(a, b, e, m, c)[0],
                               (0, 0, 0, 0, None)))
    exact = limiter(u_p, u_v, eta, tau_max, c)
    errors = [float(jnp.mean(jnp.abs(limiter(u_p, u_v, eta, tau_max, c._replace(temperature=t))
                                     - exact))) for t in (0.1, 0.01, 1e-3, 1e-5)]
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 1e-3 * errors[0]
    np.testing.assert_array_equal(limiter(u_p, u_v, eta, tau_max, c._replace(temperature=0.0)), exact)


def test_limiter_gradients(ice_runs):
    u_p, u_v, eta, tau_max = _recorded(ice_runs)
    c = paper_controller("proposed")

    def total(eta_star, alpha, temperature, signals):
        params = c._replace(eta_threshold=eta_star, alpha=alpha, temperature=temperature)
        # τ̂_max depends on α through eq. (12): recompute it from α = 1 (it is ∝ 1/α in its k term)
        def one(a, b, e, m):
            return plain_limiter(a, b, e, m, params)[0]

        return jnp.sum(jax.vmap(one)(*signals))

    grad = jax.jit(jax.grad(total, argnums=(0, 1)))
    slip = (u_p, u_v, eta, tau_max)
    g_smooth = grad(0.1, 1.0, 0.05, slip)
    assert all(bool(jnp.isfinite(g)) for g in g_smooth)
    assert abs(float(g_smooth[0])) > 1e-3  # η* matters during the slip event
    g_exact = grad(0.1, 1.0, 0.0, slip)
    assert all(bool(jnp.isfinite(g)) for g in g_exact)  # no NaN in the exact law
    assert float(g_exact[0]) == 0.0  # a hard threshold has no gradient in η*
    quiet = tuple(x[:2000] for x in slip)  # t < 2 s: on the floor, far from the switching surface
    assert float(jnp.max(eta[:2000])) < 0.1
    assert all(float(g) == 0.0 for g in grad(0.1, 1.0, 0.0, quiet))


def test_closed_loop_gradients_through_a_slip_event():
    """d(loss)/d(η*, α) of a 1-s rollout on ice, smooth contact and limiter: finite and non-zero."""
    ice = make_surface([Patch(-10.0, 100.0, *ICE)])
    n = 1000
    ref = Reference(jnp.full(n, 2.0), jnp.zeros(n))
    c0 = paper_controller("proposed")

    def loss(eta_star, alpha, temperature, friction_t):
        c = c0._replace(eta_threshold=eta_star, alpha=alpha, temperature=temperature)
        traj = sim.simulate("longitudinal", lon.rolling_state(P, v=1.0), ref, P, ice, c,
                            smoothing=ContactSmoothing(friction=friction_t))
        return jnp.mean(traj.pitch**2) + jnp.mean(traj.slip**2)

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))
    smooth = g(0.1, 1.0, 0.05, 0.02)
    assert all(bool(jnp.isfinite(x)) and abs(float(x)) > 1e-8 for x in smooth), smooth
    exact = g(0.1, 1.0, 0.0, 0.0)
    assert all(bool(jnp.isfinite(x)) for x in exact), exact


@pytest.mark.parametrize(
    "override,field",
    [
        ({"gains": np.array([np.nan, -15, -15, -1.2])}, "gains"),
        ({"gains": np.array([-120.0, -15.0, -15.0])}, "gains"),
        ({"gains": np.array([-120.0, 15.0, -15.0, -1.2])}, "gains"),
        ({"eta_threshold": 0.0}, "eta_threshold"),
        ({"eta_threshold": -0.1}, "eta_threshold"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.5}, "alpha"),
        ({"temperature": -1.0}, "temperature"),
        ({"yaw_gains": np.array([-1.0, 0.0])}, "yaw_gains"),
        ({"mode": "fuzzy"}, "mode"),
        ({"dt": float("nan")}, "dt"),
    ],
)
def test_bad_controller_parameters(override, field):
    with pytest.raises(ValueError, match=field):
        validate_controller(paper_controller("proposed")._replace(**override))


def test_unknown_mode():
    with pytest.raises(ValueError, match="unknown controller mode"):
        paper_controller("bang-bang")


def test_full_model_solo_wheel_yaw_loop_splits_torque():
    data, _ = paper_scenario("solo_wheel", P, duration=4.0)
    c = paper_controller("proposed")
    traj = jax.jit(lambda: sim.simulate("full", data.initial_state, data.reference, P, data.surface, c))()
    np.testing.assert_allclose(traj.torque[:, 0] + traj.torque[:, 1], traj.info.tau, atol=1e-12)
    np.testing.assert_allclose(traj.torque[:, 1] - traj.torque[:, 0], traj.info.u_yaw, atol=1e-12)
    assert float(jnp.max(jnp.abs(traj.yaw))) < 0.2  # the yaw-rate loop holds the heading
    assert float(jnp.max(traj.info.eta[:, 0])) > float(jnp.max(traj.info.eta[:, 1]))  # left on ice
