"""The surface adversary and the smallest-μ_k claims of the worst-case study."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax import sim
from twipjax.control.controller import Reference, paper_controller
from twipjax.dynamics import longitudinal as lon
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.surface import Patch, make_surface
from twipjax.optimize import adversary as adv
from twipjax.scenarios import stack

P = paper_robot()


def test_box_and_scenario_validation():
    with pytest.raises(ValueError, match="mu_k"):
        adv.check_box(adv.SurfaceBox(mu_k=(-0.1, 0.5)))
    with pytest.raises(ValueError, match="patch_length"):
        adv.check_box(adv.SurfaceBox(patch_length=(2.0, 1.0)))
    with pytest.raises(ValueError, match="mu_k_ratio"):
        adv.check_box(adv.SurfaceBox(mu_k_ratio=1.5))
    with pytest.raises(ValueError, match="unknown scenario"):
        adv.check_scenario("icy_hill")


def test_parametrisation_stays_inside_the_box(key):
    box = adv.SurfaceBox()
    z = 10.0 * jax.random.normal(key, (200, 3))
    p = jax.vmap(lambda zz: adv.to_params(zz, box))(z)
    for name, (lo, hi) in (("patch_start", box.patch_start), ("patch_length", box.patch_length),
                           ("mu_k", box.mu_k)):
        v = np.asarray(getattr(p, name))
        assert np.all(v >= lo) and np.all(v <= hi), name
    q = adv.SurfaceParams(jnp.asarray(1.0), jnp.asarray(3.0), jnp.asarray(0.2))
    back = adv.to_params(adv.from_params(q, box), box)
    np.testing.assert_allclose([float(x) for x in back], [1.0, 3.0, 0.2], rtol=1e-6)
    s = adv.surface_of(q, box)
    assert float(s.patch_mu_s[0]) == pytest.approx(0.4) and float(s.patch_x_end[0]) == 4.0


def test_fall_objective_has_a_useful_gradient():
    """On a slippery patch, lowering μ_k raises the peak lean of pid: d objective / d μ_k < 0."""
    box = adv.SurfaceBox(mu_k=(0.05, 0.6))
    c = paper_controller("pid")
    z = adv.from_params(adv.SurfaceParams(jnp.asarray(1.0), jnp.asarray(3.0), jnp.asarray(0.13)), box)
    value, grad = jax.jit(jax.value_and_grad(
        lambda z: adv.fall_objective(z, box, "acceleration", c, P, 4500)))(z)
    assert np.all(np.isfinite(np.asarray(grad))) and float(value) > 0
    assert float(grad[2]) < 0.0, grad  # z[2] is μ_k's logit
    down = z.at[2].add(-0.5)
    assert float(jax.jit(lambda z: adv.fall_objective(z, box, "acceleration", c, P, 4500))(down)) \
        > float(value)


MU_GRID = (0.03, 0.05, 0.08, 0.1, 0.13, 0.2, 0.3, 0.5)


def test_exact_outcome_is_monotone_in_mu_k_and_proposed_beats_pid():
    """Exact longitudinal model, one patch over the whole run: a lower μ_k can only make pid fall
    (the fallen set is a prefix of the grid, and both outcomes occur on it), and the proposed
    controller survives every μ_k of the grid, including those where pid falls."""
    box = adv.SurfaceBox(mu_k=(0.02, 0.6))
    start, length = box.patch_start[0], box.patch_length[1]

    def sweep(mode):
        c = paper_controller(mode)
        return jax.jit(jax.vmap(lambda mu: adv.exact_summary(
            adv.SurfaceParams(jnp.asarray(start), jnp.asarray(length), mu), box, "acceleration", c,
            P, 6000)))(jnp.asarray(MU_GRID))

    pid, proposed = sweep("pid"), sweep("proposed")
    fell = np.asarray(pid.fell)
    assert fell[0] and not fell[-1], fell.tolist()
    assert np.all(np.diff(fell.astype(int)) <= 0), fell.tolist()  # falls only below a threshold
    assert not np.any(np.asarray(proposed.fell)), np.asarray(proposed.fell).tolist()
    assert np.all(np.asarray(pid.fall_time)[fell] < 6.0)
    # a fall is a lean past 50°; a survivor stays far from it
    assert np.all(np.asarray(pid.max_abs_pitch)[fell] > np.radians(50))
    assert np.all(np.asarray(proposed.max_abs_pitch) < np.radians(20))


def test_exact_summary_is_the_closed_loop_on_that_layout():
    """``exact_summary`` equals ``simulate_summary`` on the same patch built by ``make_surface``
    and the acceleration profile written out here; a patch the robot never reaches changes
    nothing."""
    box = adv.SurfaceBox(mu_k=(0.02, 0.6))
    c = paper_controller("pid")
    steps = 6000

    def reference(t):
        return Reference(jnp.where(t < 3.0, 1.0, 2.0), jnp.zeros_like(t))

    def direct(surface):
        return sim.simulate_summary("longitudinal", lon.rolling_state(P), reference, steps, P,
                                    surface, c)

    layouts = adv.SurfaceParams(jnp.array([1.5, 50.0]), jnp.array([2.5, 2.0]), jnp.array([0.07, 0.05]))
    got = jax.jit(jax.vmap(lambda p: adv.exact_summary(p, box, "acceleration", c, P, steps)))(layouts)
    surfaces = stack([make_surface([Patch(1.5, 4.0, 0.07 / box.mu_k_ratio, 0.07)]), make_surface()])
    want = jax.jit(jax.vmap(direct))(surfaces)
    assert np.asarray(want.fell).tolist() == [True, False]  # the patch matters; the floor is safe
    for a, b in zip(got, want):  # the far patch (from 50 m) is the floor
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
