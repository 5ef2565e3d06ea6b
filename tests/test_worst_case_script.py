"""experiments/worst_case.py end to end (quick): the μ_k sweep, the gradient adversary, the random
baselines and the full-model re-check, checked against physics and the committed full run."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "experiments" / "results" / "worst_case" / "results.json"
QUICK_GRID = ["0.02", "0.1", "0.18", "0.26", "0.34"]  # worst_case.MU_GRID[::4]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("worst_case")
    subprocess.run([sys.executable, str(ROOT / "experiments" / "worst_case.py"), "--quick",
                    "--controllers", "pid,proposed", "--starts", "2", "--steps", "2",
                    "--out", str(out)], check=True, capture_output=True, text=True)
    return out, json.loads((out / "results.json").read_text())


@pytest.mark.slow
def test_smallest_mu_sweep(quick_run):
    _, doc = quick_run
    committed = json.loads(COMMITTED.read_text())["smallest_mu_k"]
    table = doc["smallest_mu_k"]
    assert set(table) == {"acceleration", "deceleration", "solo_wheel"}
    for scenario, per in table.items():
        assert set(per) == {"pid", "proposed"}
        for name, row in per.items():
            assert list(row["fell"]) == QUICK_GRID
            fell = [row["fell"][m] for m in QUICK_GRID]
            # a fall in the quick 4 s run is a fall of the committed 8 s run (same trajectory prefix)
            for m in QUICK_GRID:
                if row["fell"][m]:
                    assert committed[scenario][name]["fell"][m], (scenario, name, m)
            # survival is monotone in μ_k on this grid: once upright, upright on all grippier ice
            assert fell == sorted(fell, reverse=True), (scenario, name, fell)
            first_up = next((m for m, f in zip(QUICK_GRID, fell) if not f), None)
            assert row["smallest_mu_k_all_above_survive"] == (None if first_up is None else float(first_up))
    for scenario in ("acceleration", "deceleration"):
        # the paper's outcome: PID falls on the paper's ice (μ_k 0.1) and on worse; the proposed
        # limiter survives every μ_k of the grid, even 0.02
        assert table[scenario]["pid"]["fell"]["0.02"] and table[scenario]["pid"]["fell"]["0.1"]
        assert not table[scenario]["pid"]["fell"]["0.34"]
        assert not any(table[scenario]["proposed"]["fell"].values())


@pytest.mark.slow
def test_adversary_and_random_baselines(quick_run):
    out, doc = quick_run
    box = doc["config"]["box"]
    assert doc["config"]["starts"] == 2 and doc["config"]["steps"] == 2
    for scenario in ("acceleration", "deceleration"):
        for name in ("pid", "proposed"):
            r = doc["adversary"][scenario][name]
            a = r["adversary"]
            assert a["rollouts"] == 4 and 0 <= a["falls"] <= 4
            assert r["random_same_rollouts"]["rollouts"] == 4
            assert 0 <= r["random_same_rollouts"]["falls"] <= 4
            assert r["random_same_wall_time"]["rollouts"] >= 4
            assert box["mu_k"][0] <= a["min_mu_k_visited"] <= box["mu_k"][1]
            assert 1 <= len(a["worst"]) <= 3
            for w in a["worst"]:
                assert box["patch_start"][0] <= w["patch_start_m"] <= box["patch_start"][1]
                assert box["patch_length"][0] <= w["patch_length_m"] <= box["patch_length"][1]
                assert box["mu_k"][0] <= w["mu_k"] <= box["mu_k"][1]
                assert isinstance(w["fell_full_model"], bool)
                # the objective is the soft peak lean (deg); the exact run's peak bounds a fall
                assert w["objective_deg"] > 0
                if w["fell_longitudinal"]:
                    assert w["max_abs_pitch_deg"] > 50
    table = (out / "table.md").read_text()
    assert table.count("| acceleration |") == 3 and table.count("| deceleration |") == 3
    assert (out / "worst_case.png").stat().st_size > 0
