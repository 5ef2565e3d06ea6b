import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from twipjax.dynamics import linear
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.friction import ContactSmoothing
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import ICE, Patch, make_surface

P = paper_robot()
FLOOR = make_surface()
ICE_ALL = make_surface([Patch(-100.0, 100.0, *ICE)])
FRICTIONLESS = make_surface(floor=(0.0, 0.0))
DT = 1e-3
ACC_TOL = 1e-9  # m/s², rad/s²: float64 rounding of one step
step = jax.jit(lon.step_with_contact)


def rollout(state, torques, surface, smoothing=ContactSmoothing()):
    def body(s, tau):
        s = lon.step(s, tau, P, surface, smoothing)
        return s, s

    return jax.lax.scan(body, state, torques)


def test_no_slip_accelerations_equal_eq_1(key):
    keys = jax.random.split(key, 20)
    for k in keys:
        a, b, c, d = jax.random.uniform(k, (4,), minval=-1, maxval=1)
        s = lon.rolling_state(P, pitch=0.3 * a, v=b, pitch_rate=c)
        tau = 8.0 * d
        new, info = step(s, jnp.array([tau / 2, tau / 2]), P, FLOOR)
        assert abs(info.friction_force) < info.mu_s * info.normal_force  # it sticks
        ax, ath = lon.no_slip_accelerations(s, tau, P)
        assert abs((new.v - s.v) / DT - ax) < ACC_TOL
        assert abs((new.pitch_rate - s.pitch_rate) / DT - ath) < ACC_TOL
        assert abs(new.v - P.r * new.wheel_rate) < 1e-12  # still rolling


@pytest.mark.parametrize("surface", [FLOOR, FRICTIONLESS], ids=["rolling", "frictionless"])
def test_energy_conserved_without_torque_or_dissipation(surface):
    s0 = lon.rolling_state(P, pitch=0.05, v=0.3, pitch_rate=0.2)
    _, traj = rollout(s0, jnp.zeros((400, 2)), surface)
    e = jax.vmap(lambda s: lon.energy(s, P))(traj)
    drop = float(lon.energy(s0, P) - e[-1])  # J; pendulum falls through ~0.8 rad
    kinetic = float(jnp.max(e - jnp.min(e)) + 1.0)
    assert float(traj.pitch[-1]) > 0.5
    # semi-implicit Euler: an O(dt) bounded energy error, no systematic dissipation
    assert abs(drop) < 2e-3 * 30.0, (drop, kinetic)


def test_frictionless_wheels_spin_freely_and_chassis_coasts():
    s0 = lon.rolling_state(P, v=0.4)
    tau = 6.0
    _, traj = rollout(s0, jnp.full((300, 2), tau / 2), FRICTIONLESS)
    forces = jax.vmap(lambda s: step(s, jnp.full(2, tau / 2), P, FRICTIONLESS)[1].friction_force)
    assert float(jnp.max(jnp.abs(forces(traj)))) == 0.0  # no horizontal force at all
    m_t = P.m_body + 2 * P.m_wheel
    momentum = m_t * traj.v + P.m_body * P.l * jnp.cos(traj.pitch) * traj.pitch_rate
    # the COM coasts; semi-implicit Euler conserves its momentum to O(dt) while the body tips
    np.testing.assert_allclose(momentum, m_t * 0.4, rtol=1e-2)
    t = DT * jnp.arange(1, 301)
    np.testing.assert_allclose(traj.wheel_rate, 0.4 / P.r + tau / (2 * P.J_wheel) * t, rtol=1e-12)
    assert float(traj.pitch[-1]) < -0.1  # the reaction torque tips the body backwards


def test_ice_slips_where_floor_grips():
    s0 = lon.rolling_state(P)
    tau = 2 * 10.0
    _, on_ice = rollout(s0, jnp.full((50, 2), tau / 2), ICE_ALL)
    _, on_floor = rollout(s0, jnp.full((50, 2), tau / 2), FLOOR)
    slip_ice = on_ice.v - P.r * on_ice.wheel_rate
    slip_floor = on_floor.v - P.r * on_floor.wheel_rate
    assert float(jnp.max(jnp.abs(slip_floor))) < 1e-12
    assert float(slip_ice[-1]) < -0.2  # wheel surface runs > 0.2 m/s ahead after 50 ms
    # sliding friction is the kinetic value: total force = mu_k N
    _, info = step(jax.tree.map(lambda x: x[-1], on_ice), jnp.array([tau / 2, tau / 2]), P,
                     ICE_ALL)
    assert float(info.friction_force) == pytest.approx(ICE[1] * float(info.normal_force), rel=1e-9)


def test_jacobian_at_upright_equals_analytic_state_space():
    def f(x4, tau):
        s = lon.LongitudinalState(x4[0], x4[1], 0.0, x4[2], x4[3], x4[2] / P.r)
        ax, ath = lon.no_slip_accelerations(s, tau, P)
        return jnp.stack([x4[2], x4[3], ax, ath])

    def f_slip_model(x4, tau):  # the slip model sticking on the floor
        s = lon.LongitudinalState(x4[0], x4[1], 0.0, x4[2], x4[3], x4[2] / P.r)
        new = lon.step(s, jnp.array([tau / 2, tau / 2]), P, FLOOR)
        return jnp.stack([x4[2], x4[3], (new.v - s.v) / DT, (new.pitch_rate - s.pitch_rate) / DT])

    a, b = linear.state_space(P)
    x0 = jnp.zeros(4)
    for fn in (f, f_slip_model):
        # measured 1.1e-13 (A) and 1.1e-16 (B)
        np.testing.assert_allclose(jax.jacobian(fn, 0)(x0, 0.0), a, atol=1e-12)
        np.testing.assert_allclose(jax.jacobian(fn, 1)(x0, 0.0), b, atol=1e-12)


def _rollout_loss(tau_bias, mu_k, temperature):
    """1-s rollout on a slippery patch under a stabilising PD; loss = mean pitch² + slip²."""
    surface = make_surface([Patch(-1.0, 100.0, 0.15, 0.1)])
    surface = surface._replace(patch_mu_k=surface.patch_mu_k.at[0].set(mu_k))
    smoothing = ContactSmoothing(friction=temperature)

    def body(s, _):
        tau = 120.0 * s.pitch + 15.0 * s.pitch_rate + tau_bias
        s = lon.step(s, jnp.array([tau / 2, tau / 2]), P, surface, smoothing)
        return s, s.pitch**2 + (s.v - P.r * s.wheel_rate) ** 2

    _, cost = jax.lax.scan(body, lon.rolling_state(P, pitch=0.05), None, length=1000)
    return jnp.mean(cost)


def test_rollout_gradient_matches_finite_differences():
    args = (jnp.asarray(10.0), jnp.asarray(0.1))  # a bias large enough to slip 4% of the time
    f = jax.jit(lambda a, b: _rollout_loss(a, b, 0.02))
    check_grads(f, args, order=1, modes=("rev",), eps=1e-5, atol=1e-4, rtol=1e-3)
    g = jax.grad(f, argnums=(0, 1))(*args)
    h = 1e-5
    fd_tau = (f(args[0] + h, args[1]) - f(args[0] - h, args[1])) / (2 * h)
    fd_mu = (f(args[0], args[1] + h) - f(args[0], args[1] - h)) / (2 * h)
    assert float(g[0]) == pytest.approx(float(fd_tau), rel=1e-4)
    assert float(g[1]) == pytest.approx(float(fd_mu), rel=1e-4)
    assert abs(float(g[1])) > 1e-6  # friction matters on this patch
    # the exact model's gradient is finite too (piecewise smooth)
    ge = jax.grad(lambda a, b: _rollout_loss(a, b, 0.0), argnums=(0, 1))(*args)
    assert all(bool(jnp.isfinite(x)) for x in ge)


def test_vmap_over_64_surfaces_equals_loop(key):
    mus = jax.random.uniform(key, (64, 2), minval=0.05, maxval=0.9)
    mu_s, mu_k = jnp.max(mus, axis=1), jnp.min(mus, axis=1)
    starts = jax.random.uniform(key, (64,), minval=0.0, maxval=0.3)
    base = make_surface([Patch(0.1, 0.5, *ICE)])

    def surface(i):
        return base._replace(
            patch_mu_s=base.patch_mu_s.at[0].set(mu_s[i]),
            patch_mu_k=base.patch_mu_k.at[0].set(mu_k[i]),
            patch_x_start=base.patch_x_start.at[0].set(starts[i]),
        )

    surfaces = jax.tree.map(lambda *xs: jnp.stack(xs), *[surface(i) for i in range(64)])
    s0 = lon.rolling_state(P, v=0.5)
    torques = jnp.full((200, 2), 6.0)
    run = jax.jit(lambda srf: rollout(s0, torques, srf)[0])
    batched = jax.vmap(run)(surfaces)
    looped = [run(jax.tree.map(lambda x: x[i], surfaces)) for i in range(64)]
    for i in range(64):
        for a, b in zip(batched, looped[i]):
            np.testing.assert_allclose(a[i], b, rtol=1e-12, atol=1e-12)
    assert float(jnp.std(batched.wheel_rate)) > 0.1  # the surfaces really differ


def test_jit_equals_eager():
    s0 = lon.rolling_state(P, pitch=0.1, v=0.2)
    a = lon.step_with_contact(s0, jnp.array([3.0, 4.0]), P, ICE_ALL)
    b = step(s0, jnp.array([3.0, 4.0]), P, ICE_ALL)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-13)


def test_motor_torque_saturates():
    s0 = lon.rolling_state(P)
    a = step(s0, jnp.array([P.torque_max, P.torque_max]), P, FRICTIONLESS)[0]
    b = step(s0, jnp.array([100.0, 100.0]), P, FRICTIONLESS)[0]
    assert float(a.wheel_rate) == float(b.wheel_rate)
