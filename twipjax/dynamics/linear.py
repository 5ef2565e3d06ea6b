"""Linear analysis of the longitudinal TWIP about the upright equilibrium (paper §2.2).

Notation: ``m_e = m_B + 2 m_W + 2 J_W / r²`` (equivalent translating mass), ``I_p = I_2 + m_B l²``,
``b = m_B l``. State ``[x, θ, V, θ̇]`` (m, rad, m/s, rad/s), input τ (N·m, total wheel torque).
Linearising eq. (1) at θ = 0::

    m_e ẍ + b θ̈ = τ / r,        b ẍ + I_p θ̈ − b g θ = −τ

Open loop (eq. 2), with ``c1 = m_e I_p − b²``, ``c2 = m_e b g``, ``c3 = (I_p + r b) / r``,
``c4 = b g / r = m_B g l / r`` and ``c5 = −(m_e + b / r)``::

    G_v(s) = V/τ = (c3 s² − c4) / (s (c1 s² − c2)),     G_θ(s) = θ/τ = c5 / (c1 s² − c2)

**Difference from the paper's Appendix A:** the paper prints ``c4 = m_B g / r``; the derivation
gives ``c4 = m_B g l / r`` (the gravity term of eq. 1 is ``m_B g l sinθ``). The paper's form is not
even dimensionally consistent with c3. twipjax uses the derived value; ``paper_coefficients``
returns the printed one for comparison. ``G_θ`` is returned with the common ``s²`` of the paper's
form cancelled.

Closed loop (eq. 3) with the baseline controller of §3 (errors are reference minus measurement,
gains negative): ``u_pitch = K_Pθ (0 − θ) + K_Dθ (0 − θ̇)``, ``u_vel = K_Pv e_v + K_Iv ∫ e_v``,
``e_v = V_ref − V``, ``τ = u_pitch + u_vel``. The characteristic polynomial is::

    P(s) = c1 s⁴ + (c3 K_Pv + c5 K_Dθ) s³ + (c3 K_Iv + c5 K_Pθ − c2) s² − c4 K_Pv s − c4 K_Iv

Since c1..c4 > 0 and c5 < 0, every coefficient is positive only if all four gains are negative,
which is the paper's Routh–Hurwitz claim (a necessary condition; Routh's array gives the rest).

LQR with integral action (:func:`lqi_design`, host-side, scipy's continuous algebraic Riccati
solver): the state ``z = [θ, e, θ̇, ξ]`` with ``e = V − V_ref`` and ``ξ = ∫ e dt`` (V_ref constant),
``ż = A_z z + B_z τ``, and ``τ = −K z`` minimises ``∫ zᵀQz + R τ² dt``; ``zᵀPz`` is the optimal
cost-to-go. With ``K = [k_θ, k_e, k_θ̇, k_ξ]`` this is the baseline law of eq. (3) with
``K_Pθ = −k_θ``, ``K_Dθ = −k_θ̇``, ``K_Pv = −k_e``, ``K_Iv = −k_ξ``.

Gains are an array ``[K_Pθ, K_Dθ, K_Pv, K_Iv]`` (N·m/rad, N·m·s/rad, N·s, N); coefficient arrays
are highest power first (the numpy / scipy / python-control convention).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from twipjax.dynamics.params import RobotParams

PAPER_GAINS = (-120.0, -15.0, -15.0, -1.2)
"""The paper's simulation gains ``[K_Pθ, K_Dθ, K_Pv, K_Iv]`` (§4)."""


class TransferFunction(NamedTuple):
    """A SISO transfer function ``num(s) / den(s)``; coefficients highest power first."""

    num: Any  # (n,)
    den: Any  # (m,)


class Coefficients(NamedTuple):
    """The c1..c5 of eq. (2)."""

    c1: Any
    c2: Any
    c3: Any
    c4: Any
    c5: Any


def _masses(params):
    m_e = params.m_body + 2 * params.m_wheel + 2 * params.J_wheel / params.r**2
    i_p = params.I_pitch + params.m_body * params.l**2
    b = params.m_body * params.l
    return m_e, i_p, b


def coefficients(params: RobotParams) -> Coefficients:
    """c1..c5 of eq. (2), derived from eq. (1) (see the module docstring for c4)."""
    m_e, i_p, b = _masses(params)
    r, g = params.r, params.g
    return Coefficients(
        c1=m_e * i_p - b**2,
        c2=m_e * b * g,
        c3=(i_p + r * b) / r,
        c4=b * g / r,
        c5=-(m_e + b / r),
    )


def paper_coefficients(params: RobotParams) -> Coefficients:
    """c1..c5 exactly as printed in the paper's Appendix A (c4 = m_B g / r)."""
    return coefficients(params)._replace(c4=params.m_body * params.g / params.r)


def state_space(params: RobotParams):
    """``(A, B)``: (4, 4) and (4,) for the state ``[x, θ, V, θ̇]`` and input τ."""
    m_e, i_p, b = _masses(params)
    det = m_e * i_p - b**2
    minv = jnp.array([[i_p, -b], [-b, m_e]]) / det
    acc_theta = minv @ jnp.array([0.0, b * params.g])
    acc_tau = minv @ jnp.array([1.0 / params.r, -1.0])
    a = jnp.zeros((4, 4)).at[0, 2].set(1.0).at[1, 3].set(1.0).at[2:, 1].set(acc_theta)
    return a, jnp.zeros(4).at[2:].set(acc_tau)


def characteristic_polynomial(params: RobotParams, gains) -> jax.Array:
    """(5,) closed-loop characteristic polynomial ``P(s)`` of eq. (3)."""
    c = coefficients(params)
    kp_th, kd_th, kp_v, ki_v = (gains[i] for i in range(4))
    return jnp.stack(
        [
            c.c1,
            c.c3 * kp_v + c.c5 * kd_th,
            c.c3 * ki_v + c.c5 * kp_th - c.c2,
            -c.c4 * kp_v,
            -c.c4 * ki_v,
        ]
    )


def transfer_functions(params: RobotParams, gains=PAPER_GAINS) -> dict[str, TransferFunction]:
    """Eq. (2) and (3): ``{"G_v", "G_theta", "H_vv", "H_theta_v"}`` as numerator/denominator."""
    c = coefficients(params)
    gains = jnp.asarray(gains, dtype=float)
    kp_v, ki_v = gains[2], gains[3]
    zero = jnp.zeros(())
    char = characteristic_polynomial(params, gains)
    return {
        "G_v": TransferFunction(jnp.stack([c.c3, zero, -c.c4]), jnp.stack([c.c1, zero, -c.c2, zero])),
        "G_theta": TransferFunction(jnp.stack([c.c5]), jnp.stack([c.c1, zero, -c.c2])),
        "H_vv": TransferFunction(jnp.polymul(jnp.stack([kp_v, ki_v]), jnp.stack([c.c3, zero, -c.c4])), char),
        "H_theta_v": TransferFunction(jnp.stack([c.c5 * kp_v, c.c5 * ki_v, zero]), char),
    }


def evaluate(tf: TransferFunction, s):
    """``tf(s)`` for a complex ``s``."""
    return jnp.polyval(tf.num, s) / jnp.polyval(tf.den, s)


def routh_first_column(poly) -> jax.Array:
    """First column of Routh's array of a polynomial (highest power first, leading coeff > 0).

    The polynomial is Hurwitz (all roots in the open left half plane) iff every entry is > 0. A zero
    entry (a marginal case) is reported as 0, which counts as not stable.
    """
    poly = jnp.asarray(poly, dtype=float)
    n = poly.shape[0]
    row_a = poly[0::2]
    row_b = poly[1::2]
    width = (n + 1) // 2
    row_a = jnp.pad(row_a, (0, width - row_a.shape[0]))
    row_b = jnp.pad(row_b, (0, width - row_b.shape[0]))
    column = [row_a[0], row_b[0]]
    for _ in range(n - 2):
        pivot = row_b[0]
        safe = jnp.where(pivot == 0, 1.0, pivot)
        new = (pivot * row_a[1:] - row_a[0] * row_b[1:]) / safe
        new = jnp.where(pivot == 0, jnp.zeros_like(new), new)
        new = jnp.pad(new, (0, 1))
        row_a, row_b = row_b, new
        column.append(new[0])
    return jnp.stack(column[:n])


def is_stabilizing(gains, params: RobotParams) -> jax.Array:
    """Routh–Hurwitz: do these gains make the linearised closed loop asymptotically stable?"""
    return jnp.all(routh_first_column(characteristic_polynomial(params, jnp.asarray(gains))) > 0)


def closed_loop_state_space(params: RobotParams, gains=PAPER_GAINS):
    """``(A_cl, B_cl)`` for the state ``[x, θ, V, θ̇, ∫e_v]`` and input ``V_ref``."""
    a, b = state_space(params)
    kp_th, kd_th, kp_v, ki_v = (jnp.asarray(gains, dtype=float)[i] for i in range(4))
    # τ = -kp_th θ - kd_th θ̇ + kp_v (V_ref - V) + ki_v ζ,   ζ̇ = V_ref - V
    k = jnp.array([0.0, -kp_th, -kp_v, -kd_th, ki_v])
    a_cl = jnp.zeros((5, 5)).at[:4, :4].set(a).at[:4, :].add(jnp.outer(b, k)).at[4, 2].set(-1.0)
    b_cl = jnp.zeros(5).at[:4].set(b * kp_v).at[4].set(1.0)
    return a_cl, b_cl


def step_response(params: RobotParams, gains=PAPER_GAINS, duration=5.0, dt=1e-3):
    """Unit-step response to ``V_ref`` (Fig. 3): ``(t, V, θ)``, each (n,) with n = duration/dt + 1.

    Exact zero-order-hold discretisation of :func:`closed_loop_state_space` (matrix exponential).
    """
    a_cl, b_cl = closed_loop_state_space(params, gains)
    aug = jnp.zeros((6, 6)).at[:5, :5].set(a_cl).at[:5, 5].set(b_cl)
    phi = jax.scipy.linalg.expm(aug * dt)
    ad, bd = phi[:5, :5], phi[:5, 5]
    n = int(round(duration / dt))

    def body(x, _):
        x = ad @ x + bd
        return x, x

    _, xs = jax.lax.scan(body, jnp.zeros(5), None, length=n)
    xs = jnp.concatenate([jnp.zeros((1, 5)), xs])
    t = jnp.arange(n + 1) * dt
    return t, xs[:, 2], xs[:, 1]


class LQIDesign(NamedTuple):
    """An LQR design with integral action about upright (module docstring)."""

    gains: Any  # (4,) K for z = [θ, V − V_ref, θ̇, ∫(V − V_ref)]: τ = −K z
    cost_to_go: Any  # (4, 4) P, the Riccati solution
    a: Any  # (4, 4) A_z
    b: Any  # (4,) B_z


def lqi_state_space(params: RobotParams):
    """``(A_z, B_z)`` of the state ``z = [θ, V − V_ref, θ̇, ∫(V − V_ref)]`` and input τ."""
    a, b = state_space(params)
    a_z = (jnp.zeros((4, 4)).at[0, 2].set(1.0).at[1, 0].set(a[2, 1]).at[2, 0].set(a[3, 1])
           .at[3, 1].set(1.0))
    return a_z, jnp.array([0.0, b[2], b[3], 0.0])


def lqi_design(params: RobotParams, q=(100.0, 10.0, 1.0, 1.0), r: float = 0.01) -> LQIDesign:
    """The LQR gains and cost-to-go of :func:`lqi_state_space` for ``Q = diag(q)`` and ``R = r``
    (host-side: concrete parameters, numpy out; raises ``ValueError`` for a non-positive weight).

    ``q`` weighs ``[θ² (1/rad²), e² (s²/m²), θ̇² (s²/rad²), ξ² (1/m²)]`` and ``r`` τ² (1/(N·m)²)."""
    import numpy as np
    import scipy.linalg

    q = np.asarray(q, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.any(q <= 0):
        raise ValueError(f"lqi_design: q must be 4 positive weights, got {q.tolist()}")
    if not (np.isfinite(r) and r > 0):
        raise ValueError(f"lqi_design: r must be > 0, got {r}")
    a_z, b_z = (np.asarray(x, dtype=float) for x in lqi_state_space(params))
    bm = b_z.reshape(4, 1)
    p = scipy.linalg.solve_continuous_are(a_z, bm, np.diag(q), np.array([[r]]))
    k = (bm.T @ p / r).reshape(4)
    return LQIDesign(gains=k, cost_to_go=p, a=a_z, b=b_z)
