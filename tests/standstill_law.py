"""A fixed law with no parameters, for the task-outcome tests: it balances and holds V = 0.

``STAND_STILL = Controller(init, step, params={})`` ignores the velocity reference: the LQR +
traction law's balance and velocity loops (:mod:`twipjax.control.lqr`) at fixed gains, with the
reference speed pinned to 0 and the traction gate held open. It never falls on the paper's
floors and never drives, so it must score survival and no task in every scenario that asks the
robot to move (tests/test_task_outcome.py).
"""

from twipjax.control.interface import Controller
from twipjax.control.lqr import lqr_init, lqr_params, lqr_step

FIXED = lqr_params(slip_threshold=1e9)  # the gate never closes: a plain LQR


def standstill_init(measurement, params, wheel_rate=(0.0, 0.0)):
    del params
    return lqr_init(measurement, FIXED, wheel_rate)


def standstill_step(state, measurement, reference, params, temperature):
    del params
    hold = reference._replace(v_ref=0.0 * reference.v_ref)
    return lqr_step(state, measurement, hold, FIXED, temperature)


STAND_STILL = Controller(init=standstill_init, step=standstill_step, params={},
                         name="stand_still")
