"""Closed loops with the compiled C controller in them: the JAX plant and sensors
(``twipjax.sim.external_loop``, vmapped over every run) step by step, the generated header (double
or single precision, optionally sanitized) computing the torques in a separate process.

Used by the float-build tests: the paper grid and the realistic matrix run through the C runtime
give the outcomes of the JAX closed loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from c_harness import BatchRuntime

from twipjax import sim
from twipjax.control.frozen import config_from_params


def measurement_rows(meas, v_ref, yaw_rate_ref) -> np.ndarray:
    """(runs, 11) controller inputs from a batch of ``Measurement`` s (in ``FrozenController.step``'s
    order)."""
    m = jax.tree.map(np.asarray, meas)
    return np.column_stack([v_ref, yaw_rate_ref, m.encoder[:, 0], m.encoder[:, 1], m.pitch,
                            m.pitch_rate, m.yaw_rate, m.imu_acc[:, 0], m.imu_acc[:, 1],
                            m.motor_torque[:, 0], m.motor_torque[:, 1]])


def run_closed_loops(robot, data, ctrl, keys, sensors, directory, reals=None, plant="full",
                     sanitize=False):
    """Fall outcome of every run through the C runtime.

    ``data``, ``ctrl``: stacked scenario data and controller parameters, one row per run (as
    ``twipjax.optimize.reproduce.grid`` builds them); ``keys``: (runs, 2) sensor-noise keys;
    ``reals``: per run, the C build's precision ("double" or "float"; default all double). One
    compiled C process per (controller mode, precision) holds its runs. Returns
    ``(fell (runs,) bool, fall_period (runs,) int, -1 if upright, torques (periods, runs, 2))``.
    """
    runs = int(np.asarray(keys).shape[0])
    periods = int(np.asarray(data.reference.v_ref).shape[-1])

    def loop(d, c, key):
        return sim.external_loop(plant, d.initial_state, robot, d.surface, c, sensors, key)

    @jax.jit
    @jax.vmap
    def start(d, c, key):
        lp = loop(d, c, key)
        return lp.carry0, lp.wheel_rate0, lp.observe(lp.carry0)

    @jax.jit
    def advance(d, c, key, carry, torques, k):
        def one(d, c, key, carry, torques):
            lp = loop(d, c, key)
            carry, _, fallen = lp.advance(carry, torques, k)
            return carry, lp.observe(carry), fallen
        return jax.vmap(one)(d, c, key, carry, torques)

    carry, rate0, meas = start(data, ctrl, keys)
    modes = np.asarray(ctrl.mode)
    reals = np.array(["double"] * runs if reals is None else list(reals))
    groups = {}
    for mode, real in sorted({(int(m), str(r)) for m, r in zip(modes, reals)}):
        idx = np.flatnonzero((modes == mode) & (reals == real))
        first = jax.tree.map(lambda x: x[idx[0]], ctrl)
        groups[(mode, real)] = (idx, BatchRuntime(config_from_params(first),
                                                  directory / f"mode{mode}_{real}",
                                                  np.asarray(rate0)[idx], real, sanitize))
    v_ref = np.asarray(data.reference.v_ref)
    yaw_ref = np.asarray(data.reference.yaw_rate_ref)
    fall_period = np.full(runs, -1)
    history = np.zeros((periods, runs, 2))
    try:
        for k in range(periods):
            rows = measurement_rows(meas, v_ref[:, k], yaw_ref[:, k])
            torques = np.zeros((runs, 2))
            for idx, runtime in groups.values():
                torques[idx] = runtime.step(rows[idx])[0]
            history[k] = torques
            carry, meas, fallen = advance(data, ctrl, keys, carry, jnp.asarray(torques), k)
            fallen = np.asarray(fallen)
            fall_period[(fall_period < 0) & fallen] = k
    finally:
        for _, runtime in groups.values():
            runtime.close()
    return fall_period >= 0, fall_period, history
