import jax
import jax.numpy as jnp
import numpy as np

from twipjax.dynamics import full
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import ICE, Patch, make_surface

P = paper_robot()
FLOOR = make_surface()
ICE_ALL = make_surface([Patch(-100.0, 100.0, *ICE)])
SPECIAL_CASE_TOL = 1e-6  # m, rad: projected Gauss-Seidel convergence over 0.5 s
step = jax.jit(full.step_with_contact)


def rollout(state, torques, surface):
    def body(s, tau):
        s, info = full.step_with_contact(s, tau, P, surface)
        return s, (s, info)

    return jax.lax.scan(body, state, torques)[1]


def test_mass_matrix_reduces_to_longitudinal_terms():
    q = jnp.array([0.3, -0.2, P.r, 0.0, 0.25, 1.0, -2.0])
    m = full.mass_matrix(q, P)
    m_t = P.m_body + 2 * P.m_wheel
    b = P.m_body * P.l
    assert np.allclose(m, m.T)
    assert np.isclose(m[0, 0], m_t) and np.isclose(m[0, 4], b * np.cos(0.25))
    assert np.isclose(m[4, 4], P.I_pitch + P.m_body * P.l**2)
    assert np.isclose(m[5, 5], P.J_wheel) and np.isclose(m[2, 4], -b * np.sin(0.25))
    assert np.all(np.linalg.eigvalsh(m) > 0)


def test_longitudinal_model_is_the_symmetric_special_case():
    """Same symmetric torques (a stabilising PD plus a 3 Hz excitation that slips on ice)."""
    t = jnp.arange(500) * 1e-3

    def torque(pitch, pitch_rate, t):
        tau = 120.0 * pitch + 15.0 * pitch_rate + 40.0 * jnp.sin(20 * t)
        return jnp.stack([tau, tau]) / 2

    for surface in (FLOOR, ICE_ALL):
        def body_lon(s, t, surface=surface):
            s = lon.step(s, torque(s.pitch, s.pitch_rate, t), P, surface)
            return s, s

        def body_full(s, t, surface=surface):
            s = full.step(s, torque(s.q[full.PITCH], s.qd[full.PITCH], t), P, surface)
            return s, s

        _, a = jax.lax.scan(body_lon, lon.rolling_state(P, pitch=0.02, v=0.5), t)
        _, b = jax.lax.scan(body_full, full.rolling_state(P, pitch=0.02, v=0.5), t)
        slip = a.v - P.r * a.wheel_rate
        if surface is ICE_ALL:
            assert float(jnp.max(jnp.abs(slip))) > 1e-3  # the comparison covers sliding
        np.testing.assert_allclose(b.q[:, full.X], a.x, atol=SPECIAL_CASE_TOL)
        np.testing.assert_allclose(b.q[:, full.PITCH], a.pitch, atol=SPECIAL_CASE_TOL)
        np.testing.assert_allclose(b.qd[:, full.WHEEL_L], a.wheel_rate, atol=10 * SPECIAL_CASE_TOL)
        np.testing.assert_allclose(b.q[:, full.Z], P.r, atol=SPECIAL_CASE_TOL)
        assert float(jnp.max(jnp.abs(b.q[:, full.YAW]))) < SPECIAL_CASE_TOL


def test_energy_conserved_frictionless():
    s0 = full.rolling_state(P, pitch=0.05, v=0.3, yaw_rate=0.5)
    traj, _ = rollout(s0, jnp.zeros((400, 2)), make_surface(floor=(0.0, 0.0)))
    e = jax.vmap(lambda q, qd: full.energy(full.FullState(q, qd), P))(traj.q, traj.qd)
    assert float(traj.q[-1, full.PITCH]) > 0.5
    assert float(jnp.max(jnp.abs(e - full.energy(s0, P)))) < 0.06  # J, of ~16 J exchanged


def test_rolling_off_the_step_falls_freely_and_lands():
    surface = make_surface(step_x=0.05, step_height=0.15)
    s0 = full.rolling_state(P, v=1.0, ground=0.15)
    # hold the wheels' torque at zero: a clean ballistic phase
    traj, info = rollout(s0, jnp.zeros((400, 2)), surface)
    z = traj.q[:, full.Z]
    airborne = info.normal_force == 0.0
    assert int(jnp.sum(airborne)) > 100  # 0.15 m at g takes ~175 ms
    i0 = int(jnp.argmax(airborne))
    vz = traj.qd[i0 + 20 : i0 + 80, full.Z]
    acc = jnp.diff(vz) / 1e-3
    np.testing.assert_allclose(acc, -P.g, rtol=0.02)  # the COM free-falls (pendulum nearly upright)
    np.testing.assert_allclose(z[-1], P.r, atol=2e-3)  # landed on the lower floor
    weight = (P.m_body + 2 * P.m_wheel) * P.g
    assert float(jnp.max(info.normal_force)) > 5 * weight  # landing impact from the dynamics


def test_solo_wheel_ice_slips_one_wheel_and_yaws():
    lane = make_surface([Patch(-10.0, 10.0, *ICE, y_min=0.0)])  # under the left wheel only
    traj, info = rollout(full.rolling_state(P), jnp.full((100, 2), 4.0), lane)
    v = traj.qd[-1]
    _, _, slip_l, slip_r = full.contact_jacobian(traj.q[-1], P) @ v
    assert float(slip_l) < -0.1 and abs(float(slip_r)) < 1e-6
    assert float(v[full.YAW]) > 0.05  # the gripping right wheel pushes: the robot turns left (CCW)
    np.testing.assert_allclose(info.mu_k[-1], [ICE[1], 0.6])


def test_vmap_over_surfaces_equals_loop(key):
    mus = jax.random.uniform(key, (8,), minval=0.05, maxval=0.5)
    base = make_surface([Patch(-1.0, 10.0, *ICE)])
    surfaces = jax.vmap(lambda m: base._replace(
        patch_mu_s=base.patch_mu_s.at[0].set(m), patch_mu_k=base.patch_mu_k.at[0].set(m / 2)))(mus)
    run = jax.jit(lambda s: rollout(full.rolling_state(P), jnp.full((50, 2), 9.0), s)[0].qd[-1])
    batched = jax.vmap(run)(surfaces)
    for i in range(8):
        np.testing.assert_allclose(batched[i], run(jax.tree.map(lambda x: x[i], surfaces)),
                                   rtol=1e-12, atol=1e-12)
