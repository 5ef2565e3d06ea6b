"""Evolution strategies behind one ask/tell interface, for the tuning benchmark (no I/O).

Notation: ``x`` (n,) the flat unconstrained parameter vector (as in
:mod:`twipjax.optimize.gradient_estimators`), minimised; ``σ₀`` the initial search scale in the
units of ``x``; ``P`` the population. Every searcher is an :class:`AskTell` of three functions
closing over its hyperparameters (the optax pattern): ``init(key) -> state``, ``ask(key, state)
-> (population (P, n), state)``, ``tell(population, fitness (P,), state, grad=None) -> state``,
and ``mean(state) -> (n,)`` the point it would return now (the search distribution's mean;
CMA-ES's best sample is a best on one training batch, not an estimate of the optimum).

* :func:`pycma_ipop`: pycma's CMA-ES (``cma``) with its default population ``4 + ⌊3 ln n⌋`` and
  IPOP restarts (on pycma's own stop criteria, from ``x0`` with the population doubled). pycma is
  host-side Python, so its state is the mutable ``cma.CMAEvolutionStrategy`` (ask/tell mutate it
  and return it); it is not jittable.
* :func:`evosax_es`: evosax's ``CMA_ES``, ``Sep_CMA_ES`` (Ros & Hansen 2008: a diagonal
  covariance, O(n) per generation where full CMA-ES is O(n²) in memory and O(n²)–O(n³) in time,
  the practical CMA at hundreds of parameters), ``Open_ES`` (Adam on the antithetic, centred-rank
  estimate) and ``GuidedES`` (Maheswaranathan et al. 2018: the search covariance leans towards the
  subspace of the last surrogate gradients, here the pathwise gradient passed to ``tell`` as
  ``grad``); ask and tell are jitted by evosax, the population's evaluation by the caller. evosax
  is the optional ``[bench]`` extra: :func:`evosax_available` says whether it is installed.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

EVOSAX_METHODS = {"evosax_cma": "CMA_ES", "evosax_sep_cma": "Sep_CMA_ES", "evosax_openes": "Open_ES",
                  "guided_es": "GuidedES"}
_COVARIANCE_METHODS = ("evosax_cma", "evosax_sep_cma")  # σ₀ is std_init; no optimiser


class AskTell(NamedTuple):
    """One searcher as five functions closing over its hyperparameters (module docstring).

    ``init(key) -> state``; ``ask(key, state) -> (population (P, n), state)``, the candidates
    to evaluate; ``tell(population, fitness (P,), state, grad=None) -> state``, their fitness
    (minimised; non-finite values are replaced, never ranked best) and optionally a surrogate
    gradient (used by GuidedES only); ``mean(state) -> (n,)``, the point the search would return
    now; ``popsize(state) -> int``, the current population size P (IPOP doubles it at a
    restart). The state may be a mutable host object (pycma) or a pytree (evosax).
    """

    init: Callable
    ask: Callable
    tell: Callable
    mean: Callable
    popsize: Callable  # state -> current population size (IPOP grows it)


def evosax_available() -> str | None:
    """``None`` if evosax imports, else the reason (for a skip message)."""
    try:
        import evosax.algorithms  # noqa: F401
    except Exception as e:  # ImportError, or a broken optional dependency (flax)
        return f"evosax (the [bench] extra) is not importable: {type(e).__name__}: {e}"
    return None


def default_popsize(n: int) -> int:
    """pycma's default population, ``4 + ⌊3 ln n⌋``."""
    return 4 + int(3 * math.log(n))


def _check(x0, sigma0):
    x0 = np.asarray(x0, dtype=float)
    if x0.ndim != 1 or x0.size < 1 or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0: need a finite (n,) vector, got shape {x0.shape}")
    if not (math.isfinite(sigma0) and sigma0 > 0):
        raise ValueError(f"sigma0 must be finite and > 0, got {sigma0}")
    return x0


class _Ipop:
    def __init__(self, x0, sigma0, seed, max_restarts):
        import cma

        self._cma, self.x0, self.sigma0, self.seed = cma, x0, sigma0, seed
        self.popsize, self.restarts, self.max_restarts = default_popsize(x0.size), 0, max_restarts
        self.es = self._new()

    def _new(self):
        # pycma reads seed 0 (and None) as "seed from the clock": shift by one, so that every
        # seed >= 0 of ours, 0 included, is a fixed pycma seed
        return self._cma.CMAEvolutionStrategy(
            self.x0, self.sigma0, {"popsize": self.popsize,
                                   "seed": 1 + self.seed + 1000 * self.restarts, "verbose": -9})


def pycma_ipop(x0, sigma0: float, seed: int, max_restarts: int = 9) -> AskTell:
    """pycma CMA-ES with IPOP restarts (module docstring); ``seed`` (an integer >= 0) makes it
    reproducible: restart r of seed s runs pycma's seed 1 + s + 1000 r."""
    x0 = _check(x0, sigma0)
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")

    def init(key=None):
        return _Ipop(x0, sigma0, int(seed), max_restarts)

    def ask(key, st):
        if st.es.stop() and st.restarts < st.max_restarts:
            st.restarts += 1
            st.popsize *= 2
            st.es = st._new()
        return np.asarray(st.es.ask()), st

    def tell(population, fitness, st, grad=None):
        f = [float(v) if math.isfinite(float(v)) else 1e6 for v in np.asarray(fitness)]
        st.es.tell(list(np.asarray(population)), f)
        return st

    return AskTell(init, ask, tell, lambda st: np.asarray(st.es.result.xfavorite),
                   lambda st: st.popsize)


class _EvoState(NamedTuple):
    state: Any
    grad: Any


def evosax_es(method: str, x0, sigma0: float, popsize: int, lr: float = 0.05) -> AskTell:
    """evosax ``method`` (a key of :data:`EVOSAX_METHODS`) from ``x0``: CMA-ES and sep-CMA-ES
    at σ₀; OpenES and
    GuidedES at a constant σ₀ with Adam (``lr``) on their estimate. Non-finite fitness is
    replaced by the population's worst finite value plus 1 (evosax ranks or weights it)."""
    if method not in EVOSAX_METHODS:
        raise ValueError(f"evosax method {method!r}: expected one of {tuple(EVOSAX_METHODS)}")
    x0 = _check(x0, sigma0)
    if popsize < 2 or (method not in _COVARIANCE_METHODS and popsize % 2):
        raise ValueError(f"{method}: popsize must be >= 2 (and even for OpenES/GuidedES), got {popsize}")
    import optax
    from evosax import algorithms

    cls = getattr(algorithms, EVOSAX_METHODS[method])
    mean0 = jnp.asarray(x0, dtype=jnp.result_type(float))
    if method in _COVARIANCE_METHODS:
        algo = cls(population_size=popsize, solution=mean0)
        params = algo.default_params.replace(std_init=sigma0)
    else:
        kw = {"subspace_dims": 1} if method == "guided_es" else {}
        algo = cls(population_size=popsize, solution=mean0, optimizer=optax.adam(lr),
                   std_schedule=optax.constant_schedule(sigma0), **kw)
        params = algo.default_params

    def init(key):
        return _EvoState(algo.init(key, mean0, params), None)

    def ask(key, st):
        s = st.state
        if method == "guided_es" and st.grad is not None:
            s = s.replace(grad=jnp.asarray(st.grad, dtype=mean0.dtype))
        pop, s = algo.ask(key, s, params)
        return pop, _EvoState(s, None)

    def tell(population, fitness, st, grad=None):
        f = jnp.asarray(fitness, dtype=mean0.dtype)
        ok = jnp.isfinite(f)
        worst = jnp.max(jnp.where(ok, f, -jnp.inf))
        f = jnp.where(ok, f, jnp.where(jnp.isfinite(worst), worst + 1.0, 1e6))
        s, _ = algo.tell(jax.random.PRNGKey(0), population, f, st.state, params)
        return _EvoState(s, grad)

    return AskTell(init, ask, tell, lambda st: st.state.mean, lambda st: popsize)
