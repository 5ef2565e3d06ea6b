"""The frozen runtime's blended switch (``blend_width`` w > 0) against the JAX law, step by step.

With a blend, the limiter engages gradually: at T = 0, ``gate = clip((ζ − η*) / w, 0, 1)``
(module docstring of :mod:`twipjax.control.controller`), so the velocity input is a convex mix of
the clipped and the unclipped command. The paper grid and the closed-loop variant runs exercise
the blend only briefly; here the slip indicator is swept slowly through the whole band
[η*, η* + w] and back, by a hand-made IMU reading, and ``FrozenController`` must follow
``controller_step`` and the closed form at every period.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twipjax.control.controller import (
    Reference,
    SwitchingParams,
    controller_step,
    init_state,
    limiter_gate,
    paper_controller,
)
from twipjax.control.frozen import FrozenController, config_from_params, switch_gate
from twipjax.dynamics.params import paper_robot
from twipjax.dynamics.sensors import Measurement

P = paper_robot()
ETA_STAR, WIDTH = 0.1, 0.05  # η* (the paper's) and the blend width w
STEPS = 400
# JAX vs the Python runtime: the same operations in the same order (test_frozen.py measured
# 2.8e-14 N·m on the paper grid)
EQUIV_RTOL = 1e-12  # relative, float64
EQUIV_ATOL = 3e-13  # N·m, and on the gate in [0, 1]
GATE_TOL = 1e-12  # the gate against clip((ζ − η*) / w, 0, 1)
INDICATOR_RTOL = 1e-12  # η from a_x: a product and a quotient


def test_switch_gate_port_equals_limiter_gate_and_the_ramp():
    """``frozen.switch_gate`` and ``controller.limiter_gate`` at T = 0 agree on a grid through and
    beyond the blend band, with and without hysteresis, and both equal clip((ζ − η*)/w, 0, 1) when
    the last gate was 0."""
    for release, gate_prev in ((1.0, 0.0), (0.6, 0.0), (0.6, 0.7)):
        sw = SwitchingParams(release_ratio=release, blend_width=WIDTH)
        for zeta in np.linspace(0.0, 0.25, 51):
            port = switch_gate(zeta, ETA_STAR, gate_prev, release, WIDTH)
            law = float(limiter_gate(zeta, ETA_STAR, gate_prev, sw, 0.0))
            assert port == pytest.approx(law, abs=EQUIV_ATOL), (release, gate_prev, zeta)
            if gate_prev == 0.0:
                ramp = min(max((zeta - ETA_STAR) / WIDTH, 0.0), 1.0)
                assert port == pytest.approx(ramp, abs=GATE_TOL), zeta
    # the middle of the band is half engaged; a quarter of the way in, a quarter
    assert switch_gate(ETA_STAR + WIDTH / 2, ETA_STAR, 0.0, 1.0, WIDTH) == pytest.approx(0.5)
    assert switch_gate(ETA_STAR + WIDTH / 4, ETA_STAR, 0.0, 1.0, WIDTH) == pytest.approx(0.25)


def sweep_inputs():
    """(STEPS, 11) runtime inputs: at rest upright, V_ref = 1 m/s, 1 N·m measured per wheel, and
    an IMU a_x that sweeps the indicator η = |a_x| / (r ω̇_max) from 0 to 0.2 and back (the wheels
    do not turn, so η is the chassis acceleration alone)."""
    eta = 0.2 * np.concatenate([np.linspace(0.0, 1.0, STEPS // 2), np.linspace(1.0, 0.0, STEPS // 2)])
    ax = eta * P.r * P.wheel_acc_max
    z, one = np.zeros(STEPS), np.ones(STEPS)
    return np.column_stack([one, z, z, z, z, z, z, ax, -P.g * one, one, one]), eta


def test_frozen_blend_follows_the_jax_law_step_by_step():
    """Through the sweep: the runtime's torques and gate equal the JAX law's at every period, the
    gate is the blend ramp of the indicator, and the velocity input is the ramp's mix of the
    clipped (±(|τ̂_max| + ρ dt)) and unclipped command."""
    params = paper_controller("proposed", switching=SwitchingParams(blend_width=WIDTH))
    inputs, eta = sweep_inputs()
    v_ref, yaw_ref, wl, wr, pitch, rate, yaw, ax, az, tl, tr = inputs.T
    meas = Measurement(imu_acc=jnp.column_stack([ax, az]), pitch=jnp.asarray(pitch),
                       pitch_rate=jnp.asarray(rate), yaw_rate=jnp.asarray(yaw),
                       encoder=jnp.column_stack([wl, wr]), motor_torque=jnp.column_stack([tl, tr]))
    refs = Reference(jnp.asarray(v_ref), jnp.asarray(yaw_ref))

    @jax.jit
    def run(state):
        def body(s, xs):
            torques, s, info = controller_step(s, xs[0], xs[1], params)
            return s, (torques, info)

        return jax.lax.scan(body, state, (meas, refs))[1]

    torques, info = run(init_state(jax.tree.map(lambda x: x[0], meas), params))
    runtime = FrozenController(config_from_params(params))
    got, gates, u_vel = [], [], []
    for row in inputs:
        got.append(runtime.step(*row))
        assert runtime.fault is None
        gates.append(runtime.last_info["limiter"])
        u_vel.append(runtime.last_info["u_vel"])
    got, gates, u_vel = np.array(got), np.array(gates), np.array(u_vel)
    np.testing.assert_allclose(got, torques, rtol=EQUIV_RTOL, atol=EQUIV_ATOL)
    np.testing.assert_allclose(gates, info.limiter, rtol=0, atol=EQUIV_ATOL)
    # the closed form of the blend, and the sweep covered the whole band
    np.testing.assert_allclose(gates, np.clip((np.asarray(info.indicator) - ETA_STAR) / WIDTH, 0, 1),
                               rtol=0, atol=GATE_TOL)
    np.testing.assert_allclose(info.indicator, eta, rtol=INDICATOR_RTOL, atol=0)
    band = (gates > 0.05) & (gates < 0.95)
    assert band.sum() > 50 and gates.max() == 1.0 and gates.min() == 0.0
    command = np.asarray(info.u_vel_command)
    bound = np.abs(np.asarray(info.tau_max)) + params.mtt_slew_rate * params.dt
    mix = gates * np.clip(command, -bound, bound) + (1.0 - gates) * command
    np.testing.assert_allclose(u_vel, mix, rtol=EQUIV_RTOL, atol=EQUIV_ATOL)
    assert np.all(np.abs(command) > bound)  # the clip binds, so the gate shows in the torque
