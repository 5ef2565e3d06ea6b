"""Truncated backpropagation on the closed loop: sim.simulate_reduce's ``gradient_cut`` and
tuning.example_loss's ``truncation`` (windows, contact-switch cuts, the LQR terminal value).

Longitudinal plant, a few hundred periods: one compile per function, each shared by the cases.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.dynamics import linear, longitudinal
from twipjax.dynamics.friction import ContactSmoothing
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import make_surface
from twipjax.optimize import gradient_estimators as ge
from twipjax.optimize import monte_carlo as mc
from twipjax.optimize import tuning as tu

ROBOT = paper_robot()
BASE = paper_controller("proposed", model=ROBOT, estimator_gradients=0.0)
U0 = tu.from_controller(BASE)
STEPS = 300
# a deceleration on ice from the start (every draw the same): the wheels stick and slip
ICE = mc.Distributions(ice_mu_s=(0.06, 0.06), ice_mu_k_ratio=(0.5, 0.5), patch_start=(-1.0, -1.0),
                       patch_length=(20.0, 20.0), v_start=(1.2, 1.2), v_step=(-1.2, -1.2),
                       t_step=(0.05, 0.05), initial_pitch_deg=(1.0, 1.0))
DRY = ICE._replace(ice_mu_s=(2.5, 2.5), ice_mu_k_ratio=(1.0, 1.0))  # a "patch" that holds
P_BAR = tu.value_matrix(ROBOT)


@pytest.fixture(scope="module")
def loss_and_grad():
    @partial(jax.jit, static_argnums=0)  # a Distributions is hashable: one compile per surface
    def f(dist, window, switch, value_on):
        tr = tu.Truncation(window=window, contact_switch=switch, value=P_BAR * value_on)
        return jax.value_and_grad(lambda u: tu.example_loss(
            0, u, BASE, 5, dist, ROBOT, STEPS, STEPS, 0.05, 0.01, truncation=tr))(U0)

    @partial(jax.jit, static_argnums=0)
    def plain(dist):
        return jax.value_and_grad(lambda u: tu.example_loss(
            0, u, BASE, 5, dist, ROBOT, STEPS, STEPS, 0.05, 0.01))(U0)

    return f, plain


def _flat(g):
    return np.asarray(tu.flatten(g, tu.PAPER_FIELDS))


def _switches(dist):
    key = jax.random.fold_in(jax.random.PRNGKey(5), 0)
    kp, _, kn = jax.random.split(key, 3)
    p = mc.sample_params(kp, dist, "random")
    robot = mc.perturbed_robot(p, ROBOT)
    t = jnp.arange(STEPS) * 1e-3
    ref = Reference(jnp.where(t >= p.t_step, p.v_end, p.v_start), jnp.zeros(STEPS))
    tr = sim.simulate("longitudinal", longitudinal.rolling_state(robot, pitch=p.initial_pitch,
                                                                   v=p.v_initial),
                      ref, robot, mc.sample_surface(p), BASE._replace(temperature=0.05),
                      mc.sample_sensors(p), kn, ContactSmoothing(friction=0.01))
    mode = np.asarray(ge.contact_mode(tr.slip, 1e-3))
    return int(np.sum(np.any(mode[1:] != mode[:-1], axis=1)))


def test_no_cut_is_the_plain_loss_and_gradient(loss_and_grad):
    f, plain = loss_and_grad
    l0, g0 = plain(ICE)
    l1, g1 = f(ICE, 0, False, 1.0)  # a value matrix but no cut: nothing is added
    # two programs (with and without the cut machinery): XLA may round their last bit apart
    # (measured 2.2e-16 relative in a clean-clone run)
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-12)
    np.testing.assert_allclose(_flat(g1), _flat(g0), rtol=1e-12, atol=0)
    l2, g2 = f(ICE, STEPS + 10, False, 1.0)  # one window longer than the rollout
    np.testing.assert_allclose(_flat(g2), _flat(g0), rtol=1e-12, atol=0)
    # a window ending on the horizon's last period: no cut (and no value) beyond the horizon
    _, g3 = f(ICE, STEPS, False, 1.0)
    np.testing.assert_allclose(_flat(g3), _flat(g0), rtol=1e-12, atol=0)


def test_windows_and_values_change_the_gradient_not_the_loss(loss_and_grad):
    f, plain = loss_and_grad
    l0, g0 = plain(ICE)
    flats = {}
    for window, value_on in ((50, 0.0), (50, 1.0), (10, 1.0)):
        l, g = f(ICE, window, False, value_on)
        np.testing.assert_allclose(float(l), float(l0), rtol=1e-12)  # the value is the loss's
        flats[(window, value_on)] = _flat(g)
        assert np.all(np.isfinite(flats[(window, value_on)]))
        assert np.linalg.norm(flats[(window, value_on)] - _flat(g0)) > 1e-3 * np.linalg.norm(
            _flat(g0))
    # the terminal value contributes: with and without it differ
    assert np.linalg.norm(flats[(50, 1.0)] - flats[(50, 0.0)]) > 1e-3 * np.linalg.norm(_flat(g0))


def test_contact_switch_cuts_only_where_a_wheel_switches(loss_and_grad):
    f, _ = loss_and_grad
    assert _switches(ICE) >= 3  # stick-slip on the ice
    assert _switches(DRY) == 0
    _, g_ice = f(ICE, 0, False, 1.0)
    _, g_ice_cut = f(ICE, 0, True, 1.0)
    assert np.linalg.norm(_flat(g_ice_cut) - _flat(g_ice)) > 1e-3 * np.linalg.norm(_flat(g_ice))
    _, g_dry = f(DRY, 0, False, 1.0)
    _, g_dry_cut = f(DRY, 0, True, 1.0)  # no switch: no cut, the same gradient
    np.testing.assert_allclose(_flat(g_dry_cut), _flat(g_dry), rtol=1e-12, atol=0)


def test_value_matrix_is_the_lqr_cost_to_go_per_period():
    w = tu.LossWeights()
    design = linear.lqi_design(ROBOT, q=(w.pitch, w.tracking, 1e-6, 1e-6),
                               r=w.effort / (2 * ROBOT.torque_max) ** 2)
    np.testing.assert_allclose(P_BAR, np.asarray(design.cost_to_go) / 1e-3, rtol=1e-12)
    np.testing.assert_allclose(tu.value_matrix(ROBOT, dt=2e-3), P_BAR / 2, rtol=1e-12)
    np.testing.assert_allclose(P_BAR, P_BAR.T, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(P_BAR) > 0)
    # heavier pitch weight: a larger cost-to-go of a pure pitch error
    heavy = tu.value_matrix(ROBOT, w._replace(pitch=10.0))
    assert heavy[0, 0] > P_BAR[0, 0]
    with pytest.raises(ValueError, match="dt"):
        tu.value_matrix(ROBOT, dt=0.0)


def test_sim_gradient_cut_stops_the_state_path():
    """d/dθ₀ of Σ_k θ_k² with the carry cut at period 10: the sum over the first 10 periods'."""
    surface = make_surface()
    ctrl = BASE

    def total(theta0, cut_from, steps):
        init = longitudinal.rolling_state(ROBOT, pitch=theta0)

        def reduce(acc, row, k, was_stopped, bad):
            return (acc[0] + row.pitch ** 2, acc[1] + 1)

        acc = sim.simulate_reduce("longitudinal", init, lambda t: Reference(0.0, 0.0), steps,
                                  ROBOT, surface, ctrl, reduce, (jnp.zeros(()), jnp.zeros((), int)),
                                  gradient_cut=lambda a: a[1] >= cut_from)
        return acc[0]

    g_cut = jax.grad(total)(0.02, 10, 40)
    g_first = jax.grad(total)(0.02, 10_000, 10)
    g_full = jax.grad(total)(0.02, 10_000, 40)
    np.testing.assert_allclose(float(g_cut), float(g_first), rtol=1e-12)
    assert abs(float(g_full) - float(g_cut)) > 0.01 * abs(float(g_cut))
    assert float(jax.grad(total)(0.02, 0, 40)) == 0.0  # cut at the start: θ₀ has no path
    np.testing.assert_allclose(float(total(0.02, 10, 40)), float(total(0.02, 10_000, 40)),
                               rtol=1e-15)
