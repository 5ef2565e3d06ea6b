"""MuJoCo contact model: generated MJCF, MJX backend, native MuJoCo, cross-validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.control.frozen import FrozenController
from twipjax.dynamics import full, mjx_plant
from twipjax.dynamics.mjcf import mj_model
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import ICE, Patch, make_surface
from twipjax.scenarios import paper_scenario, stack

pytestmark = pytest.mark.mjx
P = paper_robot()
FLOOR_PITCH_TOL = 5e-4  # rad: analytic vs MJX, 1 s of small motions on the floor
FLOOR_SPEED_TOL = 1e-3  # m/s
SLIP_ONSET_WINDOW = 0.03  # s
NATIVE_TOL = 2e-8  # m/rad, MJX vs MuJoCo C, same model and inputs, 200 steps (float64): measured 1.7e-9


def test_mjcf_is_generated_from_parameters():
    robot = P._replace(m_body=20.0, l=0.2, r=0.15, track=0.5, J_wheel=0.03, K_wheel=0.016)
    surface = make_surface([Patch(1.0, 3.0, 0.3, 0.1), Patch(4.0, 5.0, *ICE, y_min=0.0)],
                           step_x=2.0, step_height=0.15)
    m = mj_model(robot, surface)
    assert m.nu == 2 and m.nsensordata == 8 and m.opt.timestep == 1e-3
    np.testing.assert_allclose(m.body_mass[1:], [20.0, P.m_wheel, P.m_wheel])
    np.testing.assert_allclose(m.body_ipos[1], [0, 0, 0.2])
    np.testing.assert_allclose(m.body_inertia[2], [0.016, 0.03, 0.016])
    np.testing.assert_allclose(m.body_pos[2], [0, 0.25, 0])
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-P.torque_max, P.torque_max]] * 2)
    # friction mapping: MuJoCo's single coefficient is the kinetic one (documented choice)
    np.testing.assert_allclose(m.geom_friction[:3, 0], [0.6, 0.1, 0.1], rtol=1e-6)
    np.testing.assert_allclose(mj_model(robot, surface, friction_blend=1.0).geom_friction[:3, 0],
                               [0.8, 0.3, 0.2], rtol=1e-6)
    # the lane patch covers y >= 0 only, the platform ends at the step edge at the right height
    ice1 = m.geom_pos[2], m.geom_size[2]
    assert ice1[0][1] - ice1[1][1] == pytest.approx(0.0, abs=1e-9)
    assert m.geom_pos[5][0] + m.geom_size[5][0] == pytest.approx(2.0)
    assert 2 * m.geom_size[5][2] == pytest.approx(0.15)


def test_native_mujoco_runs_the_frozen_controller():
    from twipjax.dynamics.mujoco_native import NativeTwip, run_frozen

    data, _ = paper_scenario("acceleration", P, duration=6.0)
    v_ref = np.asarray(data.reference.v_ref)
    sink = mjx_plant.base_model()[2]
    result = {}
    for mode in ("pid", "proposed"):
        plant = NativeTwip(P, data.surface)
        plant.reset(sink=sink)
        result[mode] = run_frozen(plant, FrozenController.paper(mode), v_ref)
    assert result["pid"]["fall_time"] is not None and 3.0 < result["pid"]["fall_time"] < 5.0
    assert result["proposed"]["fall_time"] is None
    assert result["proposed"]["x"][-1] > 4.0  # it left the ice
    assert result["proposed"]["limiter"].max() == 1.0


@pytest.fixture(scope="module")
def cross_runs():
    """Floor (small motions, V_ref 0.3 m/s) and ice (paper acceleration, PID): analytic and MJX."""
    n = 3500
    acc, _ = paper_scenario("acceleration", P, duration=n * 1e-3)
    floor = make_surface()
    surfaces = stack([floor, acc.surface])
    refs = stack([Reference(jnp.full(n, 0.3), jnp.zeros(n)), acc.reference])
    ctrls = stack([paper_controller("proposed"), paper_controller("pid")])
    out = {}
    for plant, init in (("full", full.rolling_state(P)),
                        ("mjx", mjx_plant.rolling_state(P, surface=floor))):
        run = jax.jit(jax.vmap(lambda s, r, c, init=init, plant=plant: sim.simulate(
            plant, init, r, P, s, c)))
        out[plant] = run(surfaces, refs, ctrls)
    return out


def test_analytic_and_mjx_agree_on_the_floor(cross_runs):
    a, m = (jax.tree.map(lambda x: x[0, :1000], cross_runs[k]) for k in ("full", "mjx"))
    assert float(jnp.max(jnp.abs(a.pitch))) > 0.02  # the comparison covers real motion
    assert float(jnp.max(jnp.abs(a.pitch - m.pitch))) < FLOOR_PITCH_TOL
    assert float(jnp.max(jnp.abs(a.v - m.v))) < FLOOR_SPEED_TOL


def test_slip_onset_at_the_same_event(cross_runs):
    onset = {}
    for k in ("full", "mjx"):
        slip = np.abs(np.asarray(cross_runs[k].slip[1])).max(axis=1)
        t = np.asarray(cross_runs[k].t[1])
        onset[k] = t[np.argmax(slip > 0.05)]
        assert slip.max() > 1.0  # the PID run really slips on the ice
    assert 3.0 <= onset["full"] < 3.2  # at the reference step, on the ice
    assert abs(onset["full"] - onset["mjx"]) < SLIP_ONSET_WINDOW, onset


def test_mjx_matches_native_mujoco_step_by_step():
    """Same generated model and inputs, 200 steps, crossing onto an ice plate: MJX vs C."""
    import mujoco
    from mujoco import mjx

    surface = make_surface([Patch(0.05, 5.0, *ICE)])
    mx = mjx_plant.model_for(P, surface)
    m = mj_model(P, surface)  # the C model straight from the generated MJCF
    d0 = mjx_plant.rolling_state(P, v=0.5, pitch=0.02, surface=surface)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(d0.qpos), np.asarray(d0.qvel)
    torques = np.stack([4.0 + 6.0 * np.sin(0.05 * np.arange(200))] * 2, axis=1)

    def body(data, tau):
        data = mjx.step(mx, data.replace(ctrl=tau))
        return data, (data.qpos, data.qvel)

    _, (qpos, qvel) = jax.jit(lambda: jax.lax.scan(body, d0, jnp.asarray(torques)))()
    worst = 0.0
    for k in range(200):
        d.ctrl[:] = torques[k]
        mujoco.mj_step(m, d)
        worst = max(worst, float(np.max(np.abs(np.asarray(qpos[k]) - d.qpos))))
    assert d.qpos[0] > 0.1  # it did roll onto the plate
    assert worst < NATIVE_TOL, worst


def test_friction_varies_per_environment_without_recompiling():
    base = make_surface([Patch(-1.0, 5.0, *ICE)])

    def surface(mu_k):
        return base._replace(patch_mu_k=base.patch_mu_k.at[0].set(mu_k),
                             patch_mu_s=base.patch_mu_s.at[0].set(mu_k))

    init = mjx_plant.rolling_state(P, surface=base)

    def rollout(s):
        def body(d, _):
            d, _ = mjx_plant.step_with_contact(d, jnp.full(2, 6.0), P, s)
            return d, None

        d, _ = jax.lax.scan(body, init, None, length=100)
        kin = mjx_plant.kinematics(d, d, jnp.zeros(2), 1.0, P)
        return kin.v - P.r * kin.wheel_rate[0]

    run = jax.jit(jax.vmap(rollout))
    slip = np.asarray(run(stack([surface(m) for m in (0.05, 0.2, 0.8)])))
    assert slip[0] < slip[1] - 0.1 and abs(slip[2]) < 0.02, slip  # less friction, more spin
    # a new friction set and a new patch layout (the ice moved away: the wheels grip) reuse it
    like = base.patch_x_start  # same dtype, not weakly typed: a weak type would recompile
    moved = [surface(m)._replace(patch_x_start=jnp.full_like(like, 3.0),
                                 patch_x_end=jnp.full_like(like, 4.0)) for m in (0.05, 0.3, 0.5)]
    slip_moved = np.asarray(run(stack(moved)))
    assert run._cache_size() == 1
    assert abs(slip_moved[0]) < 0.02  # same μ as before, but the ice is no longer under the robot


def test_mjx_gradient_through_a_rollout_matches_finite_differences():
    """Reverse mode through 40 MJX steps (iterations = 1) w.r.t. a gain scale."""
    floor = make_surface()
    init = mjx_plant.rolling_state(P, pitch=0.03, surface=floor, options=mjx_plant.GRADIENT_OPTIONS)
    n = 40
    ref = Reference(jnp.full(n, 0.5), jnp.zeros(n))
    base = paper_controller("proposed")

    def loss(scale):
        c = base._replace(gains=base.gains * scale)
        traj = sim.simulate("mjx_grad", init, ref, P, floor, c)
        return jnp.sum(traj.pitch**2) + jnp.sum((traj.v - 0.5) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    value, g = value_and_grad(1.0)
    h = 1e-4  # the central difference reads the same compiled program's value (one compile)
    fd = (value_and_grad(1.0 + h)[0] - value_and_grad(1.0 - h)[0]) / (2 * h)
    assert math.isfinite(float(g)) and abs(float(g)) > 1e-6
    assert float(g) == pytest.approx(float(fd), rel=3e-8), (float(g), float(fd))  # measured 2.7e-9
