"""The surface adversary and the smallest-μ_k claims of the worst-case study."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control.controller import paper_controller
from twipjax.dynamics.params import paper_robot
from twipjax.optimize import adversary as adv
from twipjax.optimize import reproduce
from twipjax.optimize.outcomes import outcome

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


def test_smallest_mu_k_ordering_on_the_paper_layout():
    """Exact full model: pid falls at μ_k 0.08 and survives 0.2; proposed survives 0.04."""
    runs = []
    for mu, mode in ((0.08, "pid"), (0.2, "pid"), (0.04, "proposed")):
        cases, data, ctrl = reproduce.grid(P, scenarios=("acceleration",), controllers=(mode,),
                                           ice=(2 * mu, mu))
        runs.append((data, ctrl))
    data = jax.tree.map(lambda *x: jnp.concatenate(x), *[r[0] for r in runs])
    ctrl = jax.tree.map(lambda *x: jnp.concatenate(x), *[r[1] for r in runs])
    o = jax.jit(lambda d, c: jax.vmap(outcome)(reproduce.simulate_grid(P, d, c)))(data, ctrl)
    assert np.asarray(o.fell).tolist() == [True, False, False]


def test_exact_check_of_a_pid_falling_surface():
    """A long patch from 0.92 m (the study's worst pid layout) at μ_k 0.09 makes pid fall in the
    exact longitudinal model; the same layout at μ_k 0.3 does not."""
    box = adv.SurfaceBox(mu_k=(0.08, 0.6))
    c = paper_controller("pid")
    f = jax.jit(lambda p: adv.exact_summary(p, box, "acceleration", c, P, 6000))
    fell = [bool(f(adv.SurfaceParams(jnp.asarray(0.92), jnp.asarray(5.42), jnp.asarray(mu))).fell)
            for mu in (0.09, 0.3)]
    assert fell == [True, False]
