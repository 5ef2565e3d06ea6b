import json
import math

import jax.numpy as jnp
import pytest

from twipjax.dynamics import linear
from twipjax.dynamics.params import (
    RobotParams,
    paper_robot,
    robot_from_dict,
    robot_to_dict,
    validate_robot,
)
from twipjax.dynamics.surface import FLOOR, ICE, Patch, friction_at, ground_height, make_surface


def test_paper_robot_matches_table_2():
    p = paper_robot()
    assert (p.m_body, p.m_wheel, p.l, p.l_imu, p.r, p.wheel_acc_max) == (
        17.6, 2.2, 0.172, 0.300, 0.127, 183.3)
    # documented consistency: ω̇_max is the rolling wheel acceleration at full torque from rest
    c = linear.coefficients(p)
    assert 2 * p.torque_max * c.c3 / (c.c1 * p.r) == pytest.approx(p.wheel_acc_max, rel=0.01)


def test_json_round_trip():
    p = paper_robot(I_pitch=0.4)
    text = json.dumps(robot_to_dict(p))
    assert robot_from_dict(json.loads(text)) == p


@pytest.mark.parametrize(
    "field,value", [("m_body", -1.0), ("m_wheel", 0.0), ("l", math.nan), ("J_wheel", math.inf),
                    ("r", -0.1), ("I_pitch", 0.0), ("torque_max", -5.0)]
)
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        validate_robot(RobotParams()._replace(**{field: value}))
    doc = robot_to_dict(paper_robot())
    doc["params"][field] = value
    with pytest.raises(ValueError, match=field):
        robot_from_dict(doc)


def test_bad_documents():
    doc = robot_to_dict(paper_robot())
    with pytest.raises(ValueError, match="version"):
        robot_from_dict({**doc, "version": 99})
    with pytest.raises(ValueError, match="schema"):
        robot_from_dict({**doc, "schema": "something.else"})
    missing = json.loads(json.dumps(doc))
    del missing["params"]["l_imu"]
    with pytest.raises(ValueError, match="l_imu.*missing"):
        robot_from_dict(missing)
    unknown = json.loads(json.dumps(doc))
    unknown["params"]["colour"] = 1.0
    with pytest.raises(ValueError, match="colour.*unknown"):
        robot_from_dict(unknown)
    wrong_type = json.loads(json.dumps(doc))
    wrong_type["params"]["r"] = "0.127"
    with pytest.raises(ValueError, match="'r'"):
        robot_from_dict(wrong_type)


def test_surface_validation():
    with pytest.raises(ValueError, match="mu_s"):
        make_surface(floor=(-0.1, 0.0))
    with pytest.raises(ValueError, match="must not exceed"):
        make_surface([Patch(0.0, 1.0, mu_s=0.1, mu_k=0.2)])
    with pytest.raises(ValueError, match="x_start < x_end"):
        make_surface([Patch(2.0, 1.0, *ICE)])
    with pytest.raises(ValueError, match="at most"):
        make_surface([Patch(i, i + 0.5, *ICE) for i in range(5)])
    with pytest.raises(ValueError, match="step"):
        make_surface(step_height=-0.15)


def test_friction_lookup_and_lane():
    s = make_surface([Patch(2.0, 4.0, *ICE), Patch(5.0, 6.0, *ICE, y_min=0.0)])
    assert jnp.allclose(jnp.array(friction_at(s, 1.0, 0.2)), jnp.array(FLOOR))
    assert jnp.allclose(jnp.array(friction_at(s, 3.0, -0.2)), jnp.array(ICE))
    assert jnp.allclose(jnp.array(friction_at(s, 5.5, 0.2)), jnp.array(ICE))  # left lane
    assert jnp.allclose(jnp.array(friction_at(s, 5.5, -0.2)), jnp.array(FLOOR))  # right wheel
    # smooth boundaries converge to the sharp ones
    for x in (1.9, 2.1, 3.9, 4.1):
        sharp = friction_at(s, x, 0.0)[1]
        assert abs(friction_at(s, x, 0.0, 1e-4)[1] - sharp) < 1e-6
        assert abs(friction_at(s, x, 0.0, 0.05)[1] - sharp) > 1e-3


def test_step_height():
    s = make_surface(step_x=1.0, step_height=0.15)
    assert float(ground_height(s, 0.5)) == 0.15
    assert float(ground_height(s, 1.5)) == 0.0


def test_one_patch_surface_takes_the_precision_in_force():
    """The Monte-Carlo's surface template follows the run's precision: a float64 run keeps its
    patch bounds exact, and a float32 run (``monte_carlo.py`` without ``--x64``) gets float32
    arrays without a truncation warning. (A template built at import carried the import-time
    precision into every later run.)"""
    import warnings

    import jax

    from twipjax.scenarios import one_patch_surface

    with jax.enable_x64(True):
        s = one_patch_surface(0.1, 1 / 3, 0.2, 0.1)
        assert s.patch_x_end.dtype == jnp.float64 and s.patch_mu_k.dtype == jnp.float64
        assert float(s.patch_x_end[0]) == 0.1 + 1 / 3
    with jax.enable_x64(False), warnings.catch_warnings():
        warnings.simplefilter("error")
        s = one_patch_surface(0.1, 1 / 3, 0.2, 0.1)
        assert s.patch_x_end.dtype == jnp.float32
        assert float(s.patch_x_end[0]) == float(jnp.float32(0.1) + jnp.float32(1 / 3))
