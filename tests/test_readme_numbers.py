"""The README's result tables match the committed results they were printed from.

Each checked table is found by its header line and compared cell by cell with a committed JSON
under ``experiments/results/``, at the precision the README prints. Regenerate the files with
the commands in the README (e.g. ``python experiments/reproduce_paper.py --out
experiments/results/reproduce_paper --no-figures``) and this test says which cells went stale.
"""

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
RESULTS = ROOT / "experiments" / "results"


def table_rows(header_start: str) -> list[list[str]]:
    lines = README.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]])
    assert rows, header_start
    return rows


def matches(value: float, printed: str) -> bool:
    """``printed`` is ``value`` rounded to the decimals it shows (an integer's trailing zeros are
    rounding: "22500" is 3 significant figures, ±50)."""
    text = printed.replace("*", "")
    decimals = len(text.split(".")[1]) if "." in text else -(len(text) - len(text.rstrip("0")))
    return abs(value - float(text)) <= 0.5 * 10**-decimals + 1e-12


def test_paper_reproduction_table_matches_outcomes_json():
    doc = json.loads((RESULTS / "reproduce_paper" / "outcomes.json").read_text())
    runs = {(r["scenario"], r["controller"]): r for r in doc["results"]}
    rows = table_rows("| scenario | controller | ours: fell (time)")
    assert {(r[0], r[1]) for r in rows} == set(runs)
    for scenario, controller, fell, pitch, slip, final_x, _paper in rows:
        run = runs[(scenario, controller)]
        assert ("falls" in fell) == run["fell"], (scenario, controller)
        if run["fell"]:
            assert matches(run["fall_time_s"], re.search(r"\(([\d.]+) s\)", fell).group(1))
        numbers = re.findall(r"[\d.]+", pitch)
        assert matches(run["max_abs_pitch_deg"], numbers[0]), (scenario, controller, pitch)
        if "after the edge" in pitch:
            assert matches(run["max_abs_pitch_after_event_deg"], numbers[1]), (scenario, pitch)
        assert matches(run["max_wheel_slip_mps"], slip), (scenario, controller, slip)
        assert matches(run["final_position_m"], final_x), (scenario, controller, final_x)


def test_realistic_matrix_table_matches_outcomes_json():
    doc = json.loads((RESULTS / "reproduce_paper" / "outcomes.json").read_text())
    cells = {(c["scenario"], c["controller"]): c for c in doc["realistic"]}
    rows = table_rows("| scenario | pid | mtte | proposed | paper (pid / mtte / proposed) |")
    assert len(rows) == 4
    for scenario, *per_controller, _paper in rows:
        for controller, text in zip(("pid", "mtte", "proposed"), per_controller):
            cell = cells[(scenario, controller)]
            rate, lo, hi = re.fullmatch(r"\**([\d.]+)\** \[([\d.]+), ([\d.]+)\]", text).groups()
            assert matches(cell["survival"], rate), (scenario, controller, text)
            assert matches(cell["survival_ci95"][0], lo) and matches(cell["survival_ci95"][1], hi)
            assert cell["trials"] == 32


def test_sensor_tolerance_table_matches_tolerance_json():
    doc = json.loads((RESULTS / "sensor_tolerance" / "tolerance.json").read_text())
    cliffs = doc["cliffs"]
    rows = {r[0]: r[1:] for r in table_rows("| channel | pid | mtte (gyro / pitch diff.)")}
    unit = {"pitch noise": ("pitch_noise", 1e3), "gyro noise": ("gyro_noise", 1.0),
            "encoder resolution": ("encoder_cpr", 1.0)}
    names = ("mtte", "proposed", "tuned")
    for label, (channel, scale) in unit.items():
        for name, text in zip(names, rows[label][1:]):
            for law, part in zip(("", "/pitch_diff"), text.split(" / ")):
                entry = cliffs[channel][name + law]["interpolated"]
                number = re.search(r"[\d.]+(?: \d{3})?", part.replace("*", ""))
                if "none" in part:
                    assert entry is None, (label, name, law, entry)
                else:
                    assert matches(entry * scale, number.group(0).replace(" ", "")), (label, name,
                                                                                      law, entry)
