"""experiments/adaptive_threshold.py end to end (quick): the adaptive η*(μ̂, d) variant tuned,
frozen, evaluated on held-out Monte-Carlo surfaces and swept over the ice's μ_k."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from twipjax.control.controller import PAPER_ETA_THRESHOLD, params_from_frozen
from twipjax.control.frozen import FrozenController
from twipjax.optimize import switching as swm

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "experiments" / "results" / "adaptive_threshold" / "results.json"
QUICK_MUS = ["0.02", "0.08", "0.14", "0.2", "0.26"]  # adaptive_threshold.MUS[::3]


@pytest.mark.slow
def test_adaptive_threshold_quick_run(tmp_path):
    subprocess.run([sys.executable, str(ROOT / "experiments" / "adaptive_threshold.py"), "--quick",
                    "--variants", "adaptive", "--samples", "4", "--out", str(tmp_path)],
                   check=True, capture_output=True, text=True)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["study"] == "adaptive_threshold.py" and doc["config"]["variants"] == ["adaptive"]

    # tuned: the threshold's three parameters moved from their starting values, and stay valid
    start = swm.variant("adaptive").switching
    tuned = doc["tuned"]["adaptive"]
    sw = tuned["switching"]
    for field in ("friction_gain", "demand_gain"):
        assert math.isfinite(sw[field]) and sw[field] >= 0
        assert sw[field] != pytest.approx(getattr(start, field), abs=1e-4), field
    assert 0 < tuned["eta_threshold"] != pytest.approx(PAPER_ETA_THRESHOLD, abs=1e-4)
    assert sw["release_ratio"] == 1.0 and sw["blend_width"] == 0.0  # still the plain switch
    # the frozen file is the tuned controller
    frozen = FrozenController.load(tmp_path / "variants" / "adaptive_frozen_controller.json")
    back = params_from_frozen(frozen.config)
    assert float(back.eta_threshold) == pytest.approx(tuned["eta_threshold"], rel=1e-6)
    assert float(back.switching.friction_gain) == pytest.approx(sw["friction_gain"], rel=1e-6)
    assert float(back.switching.demand_gain) == pytest.approx(sw["demand_gain"], rel=1e-6)

    # held-out Monte-Carlo: the same 4 samples for both; sensor noise is what makes it chatter
    mc = doc["monte_carlo"]
    assert set(mc) == {"acceleration", "random", "acceleration, ideal sensors"}
    for table in mc.values():
        assert set(table) == {"adaptive (untuned)", "adaptive (tuned)"}
        assert all(r["samples"] == 4 and 0 <= r["survival_rate"] <= 1 for r in table.values())
    for name in ("adaptive (untuned)", "adaptive (tuned)"):
        assert (mc["acceleration, ideal sensors"][name]["switchings_per_s_mean"]
                < 0.5 * mc["acceleration"][name]["switchings_per_s_mean"])

    # the paper's acceleration scenario: the slip is detected within milliseconds, no fall, and
    # the adaptive threshold switches differently from the paper's fixed one
    det = doc["paper_acceleration_ideal"]
    a, plain = det["adaptive (tuned)"], det["plain (paper)"]
    for r in (a, plain):
        assert r["fell"] == 0.0 and r["slipped"] == 1.0 and r["detected"] == 1.0
        assert 0 <= r["detection_delay_s"] <= 0.01
    assert a["switchings_per_s"] != pytest.approx(plain["switchings_per_s"], rel=1e-3)

    # survival against μ_k on the paper's layouts; a fall in the quick 4 s run would be a fall
    # of the committed 8 s run, which has none
    committed = json.loads(COMMITTED.read_text())["fell_vs_mu_k_paper_layouts"]
    sweep = doc["fell_vs_mu_k_paper_layouts"]
    assert set(sweep) == {"acceleration", "deceleration"}
    for scenario, per in sweep.items():
        assert list(per["adaptive"]) == QUICK_MUS
        for mu, fell in per["adaptive"].items():
            assert fell is False and committed[scenario]["adaptive"][mu] is False, (scenario, mu)
    for name in ("survival_vs_mu.png", "adaptive_signals.png", "traces.png", "metrics.png",
                 "table.md"):
        assert (tmp_path / name).stat().st_size > 0
