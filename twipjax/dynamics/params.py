"""Robot parameters of the two-wheeled inverted pendulum (TWIP), as an immutable pytree.

Notation follows the paper (Table 1 and 2); units are SI throughout.

=================  ========  ==========================================================
field              symbol    meaning
=================  ========  ==========================================================
``m_body``         m_B       pendulum (chassis) mass, kg
``m_wheel``        m_W       mass of *each* wheel, kg
``l``              l         axle-to-COM distance of the pendulum, m
``l_imu``          l_IMU     axle-to-IMU distance along the pendulum axis, m
``r``              r         wheel radius, m
``wheel_acc_max``  ω̇_max     maximum wheel angular acceleration (actuator capacity), rad/s²
``I_pitch``        I_2       pendulum inertia about its COM, pitch axis, kg·m²
``I_roll``         I_1       pendulum inertia about its COM, roll axis, kg·m²
``I_yaw``          I_3       pendulum inertia about its COM, yaw (body-vertical) axis, kg·m²
``J_wheel``        J_W       spin inertia of *each* wheel incl. reflected rotor, kg·m²
``K_wheel``        -         diametral inertia of each wheel, kg·m²
``track``          d         distance between the two wheel contact points, m
``torque_max``     -         motor torque limit of *each* wheel, N·m
``g``              g         gravitational acceleration, m/s²
=================  ========  ==========================================================

The paper gives only m_B, m_W, l, l_IMU, r and ω̇_max (Table 2). The other values are physically
reasoned defaults for a 22 kg, 0.127 m-wheel research TWIP:

* ``I_pitch = 0.35``: the pendulum as a uniform 0.45 m x 0.20 m box, m(h² + w²)/12 = 0.3557,
  taken as 0.35 (1.6 % lower). Every committed result was computed with 0.35; 0.3557 (with
  K_wheel 0.01316) moves them: PID on the paper's acceleration ice falls at 3.73 s, not 3.68 s,
  with a peak slip of 19.4, not 12.9 m/s; the fastest closed-loop pole goes from −34.81 to −34.16.
* ``I_roll = 0.53``, ``I_yaw = 0.29``: the same box, 0.40 m wide.
* ``J_wheel = 0.025``: a 2.2 kg hub-motor wheel (tyre, rim and rotor) with a radius of gyration
  of 0.107 m, m k² = 0.025.
* ``torque_max = 15`` N·m per wheel. With these two values the paper's ω̇_max is reproduced as the
  wheel acceleration that both motors at their limit produce from upright rest on a gripping floor
  (the no-slip eq. 1): ``2 τ_max c₃ / (c₁ r) = 184`` rad/s² against the paper's 183.3.
* ``K_wheel = 0.0135``: the diametral inertia of the same wheel: J_W/2 (a thin disc) plus its
  0.06 m width, m_W w²/12 = 0.01316, taken as 0.0135; either satisfies the triangle inequality
  2 K_W >= J_W of a real body.
* ``track = 0.44`` m.

Sign conventions: pitch θ is positive for a forward lean; wheel angles and torques are positive
when they roll the robot forward; yaw ψ is counter-clockwise seen from above.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from twipjax.jsonio import check_document, finite_float

ROBOT_SCHEMA = "twipjax.robot"
ROBOT_SCHEMA_VERSION = 1


class RobotParams(NamedTuple):
    """Physical parameters of a TWIP; every leaf is a scalar, SI units (see module docstring)."""

    m_body: Any = 17.6
    m_wheel: Any = 2.2
    l: Any = 0.172
    l_imu: Any = 0.300
    r: Any = 0.127
    wheel_acc_max: Any = 183.3
    I_pitch: Any = 0.35
    I_roll: Any = 0.53
    I_yaw: Any = 0.29
    J_wheel: Any = 0.025
    K_wheel: Any = 0.0135
    track: Any = 0.44
    torque_max: Any = 15.0
    g: Any = 9.81


PLAUSIBLE_RANGES = {
    "m_body": (1e-3, 1e4),
    "m_wheel": (1e-4, 1e3),
    "l": (1e-4, 10.0),
    "l_imu": (1e-4, 10.0),
    "r": (1e-3, 5.0),
    "wheel_acc_max": (1e-3, 1e6),
    "I_pitch": (1e-8, 1e4),
    "I_roll": (1e-8, 1e4),
    "I_yaw": (1e-8, 1e4),
    "J_wheel": (1e-9, 1e3),
    "K_wheel": (1e-9, 1e3),
    "track": (1e-3, 10.0),
    "torque_max": (1e-4, 1e5),
    "g": (0.1, 100.0),
}
"""Closed plausible range of every field (SI units), from a 1 g toy to a 10 t vehicle.

Loaders refuse values outside it: they are typing errors (a mass in grams, a radius in mm), and
the extremes of the double range (denormals, 1e308) would make the controller's constant
``2 J_W / (α m r)`` or its products overflow or vanish."""


def paper_robot(**overrides) -> RobotParams:
    """The robot of the paper's Table 2, with the documented defaults for everything else."""
    return validate_robot(RobotParams()._replace(**overrides))


def finite_scalar(raw, label: str) -> float:
    """``float(raw)``, or ``ValueError`` starting with ``label`` if it is not a finite real scalar."""
    if isinstance(raw, (bool, str, bytes)):
        raise ValueError(f"{label}: expected a real scalar, got {type(raw).__name__}")
    try:
        value = float(raw)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{label}: expected a finite real scalar, got {str(raw)[:40]}") from None
    if not math.isfinite(value):
        raise ValueError(f"{label}: must be finite, got {value}")
    return value


def validate_robot(params: RobotParams) -> RobotParams:
    """Check a concrete ``RobotParams`` before any jit; raise ``ValueError`` naming the field.

    Every field must be a finite, strictly positive real number (masses, lengths, inertias, limits
    and g) within :data:`PLAUSIBLE_RANGES`. Returns the parameters with every leaf converted to a
    Python float.
    """
    if not isinstance(params, RobotParams):
        raise ValueError(f"expected RobotParams, got {type(params).__name__}")
    values = {}
    for name in RobotParams._fields:
        value = finite_scalar(getattr(params, name), f"robot field {name!r}")
        if value <= 0:
            raise ValueError(f"robot field {name!r}: must be > 0, got {value}")
        low, high = PLAUSIBLE_RANGES[name]
        if not low <= value <= high:
            raise ValueError(f"robot field {name!r}: must lie in [{low:g}, {high:g}] (SI units), "
                             f"got {value:g}")
        values[name] = value
    return RobotParams(**values)


def robot_to_dict(params: RobotParams) -> dict:
    """A JSON-ready document ``{"schema", "version", "params": {...}}``."""
    params = validate_robot(params)
    return {
        "schema": ROBOT_SCHEMA,
        "version": ROBOT_SCHEMA_VERSION,
        "params": dict(params._asdict()),
    }


def robot_from_dict(doc: Any) -> RobotParams:
    """Parse and validate a robot document; every field of ``RobotParams`` is required."""
    check_document(doc, ROBOT_SCHEMA, ROBOT_SCHEMA_VERSION)
    fields = doc.get("params")
    if not isinstance(fields, dict):
        raise ValueError("field 'params': expected an object of robot parameters")
    unknown = sorted(set(fields) - set(RobotParams._fields))
    if unknown:
        raise ValueError(f"robot field {unknown[0]!r}: unknown field")
    missing = [n for n in RobotParams._fields if n not in fields]
    if missing:
        raise ValueError(f"robot field {missing[0]!r}: missing")
    return validate_robot(RobotParams(**{n: finite_float(fields[n], n) for n in fields}))
