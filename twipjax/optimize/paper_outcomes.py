"""What the paper reports for its §4 scenarios: ``PAPER_REPORTED[(scenario, controller)]``.

Each entry is ``(fell, summary)``; ``fell`` is None where the paper does not say (step_down).
"""

from __future__ import annotations

PAPER_REPORTED = {
    ("acceleration", "pid"): (True, "severe wheel slip on the ice, falls forward"),
    ("acceleration", "mtte"): (True, "slip stopped, but falls: the pitch input is limited too"),
    ("acceleration", "proposed"): (False, "passes the icy section upright; slight pitch chatter"),
    ("deceleration", "pid"): (True, "PID torque not transmitted on the ice, falls backward"),
    ("deceleration", "mtte"): (True, "less slip than PID, but loses its balance"),
    ("deceleration", "proposed"): (False, "stays upright and stops on the icy section"),
    ("step_down", "pid"): (None, "wheels spin up in the air; large pitch down after landing"),
    ("step_down", "mtte"): (None, "smaller pitch fluctuation than PID"),
    ("step_down", "proposed"): (None, "smallest pitch variation of the three"),
    ("solo_wheel", "pid"): (True, "left wheel spins, heavy yaw, falls"),
    ("solo_wheel", "mtte"): (True, "less yaw, but falls"),
    ("solo_wheel", "proposed"): (False, "escapes the ice with the yaw regulated"),
}
