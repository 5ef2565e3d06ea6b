"""The docs' hand-written result tables and quoted figures match the committed results.

Tables rendered by ``experiments/render_docs.py`` are checked by ``tests/test_docs.py``; the rest
of the figures in the guide pages are checked here. Each table is found by its header line, each
quoted figure by the words around it on its page, and compared with a committed JSON under
``experiments/results/`` at the precision the page prints (a changed number in either place
fails). Regenerate the files with the commands of the contributing page (the studies' ``--check``
re-runs and compares) and this test says which cells went stale.
"""

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "guide"
PAGES = {p.stem: p.read_text() for p in sorted(GUIDE.glob("*.md"))}
"""The guide pages by name (``docs/guide/<name>.md``)."""
README = "\n".join(PAGES.values())
"""All guide pages, for finding a table by its header."""
RESULTS = ROOT / "experiments" / "results"


def table_rows(header_start: str, after: str | None = None) -> list[list[str]]:
    """The body rows of the first table whose header starts with ``header_start`` (after the line
    ``after``, if given), as lists of stripped cells."""
    lines = [line.strip() for line in README.splitlines()]  # tables inside bullets are indented
    first = 0 if after is None else lines.index(after)
    start = next(i for i, line in enumerate(lines) if i > first and line.startswith(header_start))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]])
    assert rows, header_start
    return rows


def section(page: str, heading: str | None = None) -> str:
    """The text of the guide page ``page``, or of its section from the line ``heading`` to the
    next heading of the same level."""
    text = PAGES[page]
    if heading is None:
        return text
    level = heading.split(" ")[0] + " "
    lines = text.splitlines()
    start = lines.index(heading)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith(level)), len(lines))
    return "\n".join(lines[start:end])


NUMBER = r"[−-]?\d+(?: \d{3})*(?:\.\d+)?(?:e[−+-]?\d+)?"
"""A printed number: a Unicode or ASCII minus, digits in groups of three ("20 000"), decimals, an
exponent."""


def quoted(text: str, pattern: str) -> tuple[str, ...]:
    """The groups of the one place ``pattern`` (whitespace-insensitive; ``{N}`` is a number group)
    matches in ``text``."""
    regex = pattern.replace(" ", r"\s+").replace("{N}", f"({NUMBER})")
    found = re.findall(regex, text, flags=re.S)
    assert len(found) == 1, (pattern, found)
    return found[0] if isinstance(found[0], tuple) else (found[0],)


def matches(value: float, printed: str) -> bool:
    """``printed`` is ``value`` rounded to the decimals it shows (an integer's trailing zeros are
    rounding: "22500" is 3 significant figures, ±50; "2.1e6" is ±0.05e6)."""
    text = printed.replace("*", "").replace("−", "-").replace(" ", "").replace("\u2009", "")
    if "e" in text:
        mantissa, exponent = text.split("e")
        return matches(value / 10.0 ** int(exponent), mantissa)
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


def test_linear_analysis_figures_match_linear_analysis_json():
    doc = json.loads((RESULTS / "linear_analysis" / "linear_analysis.json").read_text())
    text = section("linear")
    poles = sorted(doc["closed_loop_poles"])  # most negative first, as printed
    assert all(abs(imag) < 1e-12 for _, imag in poles)  # "all real"
    printed = quoted(text, r"closed-loop poles of our robot are {N}, {N}, {N} and {N} s⁻¹ \(all real\)")
    for (real, _), p in zip(poles, printed):
        assert matches(real, p), (real, p)
    undershoot, lean = quoted(text, r"undershoots to {N} m/s .*? leans forward by up to {N}°")
    assert matches(doc["velocity_undershoot_mps"], undershoot)
    assert matches(doc["max_forward_lean_deg"], lean)
    samples, share = quoted(text, r"over {N} log-uniform magnitudes each finds stable closed loops "
                                  r"only when all four gains are negative \({N} % of")
    assert doc["sign_pattern_samples"] == int(samples.replace(" ", ""))
    stable = {tuple(r["signs"]): r["fraction_stable"] for r in doc["sign_patterns"]}
    assert len(stable) == 16 and matches(100 * stable.pop((-1, -1, -1, -1)), share)
    assert set(stable.values()) == {0.0}  # "0 in every other pattern"


def test_linear_analysis_json_is_what_the_code_computes_now():
    """The committed file is not stale: the poles, Fig. 3 extremes and the sign table recomputed
    from the current code and robot defaults equal it (measured bit for bit; 1e-12 relative)."""
    import sys

    import jax.numpy as jnp
    import numpy as np

    from twipjax.dynamics import linear
    from twipjax.dynamics.params import paper_robot

    sys.path.insert(0, str(ROOT / "experiments"))
    import linear_analysis

    doc = json.loads((RESULTS / "linear_analysis" / "linear_analysis.json").read_text())
    robot = paper_robot()
    assert doc["robot"] == {k: float(v) for k, v in robot._asdict().items()}
    poles = np.roots(np.asarray(linear.characteristic_polynomial(robot, jnp.array(linear.PAPER_GAINS))))
    np.testing.assert_allclose(np.sort_complex(poles),
                               np.sort_complex(np.array(doc["closed_loop_poles"]) @ [1, 1j]),
                               rtol=1e-12)
    _, v, theta = linear.step_response(robot, duration=10.0)
    np.testing.assert_allclose([float(jnp.min(v)), float(np.degrees(jnp.max(theta)))],
                               [doc["velocity_undershoot_mps"], doc["max_forward_lean_deg"]],
                               rtol=1e-12)
    assert linear_analysis.sign_pattern_table(robot, doc["sign_pattern_samples"]) == \
        doc["sign_patterns"]


def test_check_mode_reports_a_changed_figure_and_ignores_timings():
    """``--check``'s comparison (experiments/_results.py): a figure changed in its 7th digit, a
    flipped boolean or a missing key is reported with its path; timings and provenance are not."""
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    from _results import differences

    doc = json.loads((RESULTS / "linear_analysis" / "linear_analysis.json").read_text())
    same = json.loads(json.dumps(doc)) | {"provenance": {"git_commit": "other"}, "wall_time_s": 9.0}
    assert differences(same, doc) == []
    changed = json.loads(json.dumps(doc))
    changed["closed_loop_poles"][1][0] *= 1 + 1e-5
    changed["stable_with_paper_gains"] = not doc["stable_with_paper_gains"]
    del changed["sign_pattern_samples"]
    assert differences(changed, doc) == [
        "$.closed_loop_poles[1][0]: " + f"{changed['closed_loop_poles'][1][0]!r}, committed "
        f"{doc['closed_loop_poles'][1][0]!r}",
        "$.sign_pattern_samples: only in the committed file",
        f"$.stable_with_paper_gains: {not doc['stable_with_paper_gains']!r}, committed "
        f"{doc['stable_with_paper_gains']!r}"]


BEYOND = "beyond"
VARIANTS = ("plain", "hysteresis", "filtered", "blend")


def _tuned_parameters(cell: str) -> dict:
    """"η* 0.061, ρ_off 0.37" -> {"η*": "0.061", "ρ_off": "0.37"} (a τ_ζ in ms)."""
    return dict(re.fullmatch(r"(η\*|ρ_off|τ_ζ|w) ([\d.]+)(?: ms)?", part.strip()).groups()
                for part in cell.split(",") if part.strip())


def test_chattering_tables_match_results_json():
    from twipjax.optimize import switching

    doc = json.loads((RESULTS / "chattering" / "results.json").read_text())
    assert doc["config"] | {"variants": list(VARIANTS)} == doc["config"]
    assert (doc["config"]["steps"], doc["config"]["batch"], doc["config"]["samples"],
            doc["config"]["held_out_seed"]) == (40, 16, 1000, 1000)  # as the text says
    acc = doc["monte_carlo"]["acceleration"]
    rows = table_rows("| variant (frozen file) | tuned parameters | survival [95 %]")
    assert len(rows) == 2 * len(VARIANTS)
    for label, params, survival, switchings, osc in rows:
        name = label.split(" ")[0].rstrip(",")
        tuned = "untuned" not in label
        r = acc[f"{name} ({'tuned' if tuned else 'untuned'})"]
        rate, lo, hi = re.fullmatch(r"([\d.]+) \[([\d.]+), ([\d.]+)\]", survival).groups()
        assert matches(r["survival_rate"], rate), label
        assert matches(r["survival_wilson95"][0], lo) and matches(r["survival_wilson95"][1], hi)
        assert matches(r["switchings_per_s_mean"], switchings), label
        assert matches(r["pitch_oscillation_rms_deg_median"], osc), label
        if tuned:
            assert f"`{name}.json`" in label
            t = doc["tuned"][name]
            fields = {"η*": t["eta_threshold"], "ρ_off": t["switching"]["release_ratio"],
                      "τ_ζ": 1e3 * t["switching"]["indicator_time_constant"],
                      "w": t["switching"]["blend_width"]}
            printed = _tuned_parameters(params)
            assert printed and all(matches(fields[k], v) for k, v in printed.items()), label
            # the shipped frozen file is this run's tuned variant
            shipped = json.loads((ROOT / "experiments" / "frozen_variants" / f"{name}.json").read_text())
            assert shipped["eta_threshold"] == t["eta_threshold"], name
            assert {k: shipped["switching"][k + "_s" if k.endswith("constant") else k]
                    for k in ("release_ratio", "blend_width")} == \
                {k: t["switching"][k] for k in ("release_ratio", "blend_width")}, name
        else:  # the untuned variants are the library's defaults, as the label says
            sw = switching.variant(name).switching
            printed = dict(re.findall(r"(ρ_off|τ_ζ|w|η\*) ([\d.]+)", label + " " + params))
            defaults = {"ρ_off": sw.release_ratio, "τ_ζ": 1e3 * sw.indicator_time_constant,
                        "w": sw.blend_width, "η*": 0.1}
            assert printed and all(matches(defaults[k], v) for k, v in printed.items()), label

    ideal = doc["monte_carlo"]["acceleration, ideal sensors"]
    rows = table_rows("| ideal sensors | switchings/s | pitch osc. RMS (deg) | detection delay")
    assert [r[0] for r in rows] == [f"{n} (tuned)" for n in VARIANTS]
    for name, switchings, osc, delay in rows:
        r = ideal[name]
        d50, d90 = delay.split(" / ")
        assert matches(r["switchings_per_s_mean"], switchings.replace("*", "")), name
        assert matches(r["pitch_oscillation_rms_deg_median"], osc.replace("*", "")), name
        assert matches(r["detection_delay_ms_median"], d50) and matches(r["detection_delay_ms_q90"], d90)


def test_chattering_quoted_figures_match_results_json():
    doc = json.loads((RESULTS / "chattering" / "results.json").read_text())
    text = section(BEYOND, "## One switch law, five variants")
    mc = doc["monte_carlo"]
    acc, rnd, ideal = mc["acceleration"], mc["random"], mc["acceleration, ideal sensors"]
    det = doc["paper_acceleration_ideal"]
    sw = {k: v["switchings_per_s_mean"] for k, v in acc.items()}
    assert all(v["detection_delay_ms_median"] == 0 for v in acc.values())  # "median 0 ms"
    lo, hi, *per = quoted(text, r"survival {N}–{N} for every variant, switchings/s {N} plain, {N} "
                                r"hysteresis, {N} filtered, {N} blend, all tuned")
    rates = [v["survival_rate"] for v in rnd.values()]
    assert matches(min(rates), lo) and matches(max(rates), hi)
    for name, p in zip(VARIANTS, per):
        assert matches(rnd[f"{name} (tuned)"]["switchings_per_s_mean"], p), name
    lo, hi = quoted(text, r"every interval overlaps every other \({N}–{N}")
    rates = [v["survival_rate"] for v in acc.values()]
    assert matches(min(rates), lo) and matches(max(rates), hi)
    assert max(v["survival_wilson95"][0] for v in acc.values()) < \
        min(v["survival_wilson95"][1] for v in acc.values())  # "every interval overlaps"
    printed = quoted(text, r"tuned against tuned \({N} vs {N} switchings/s; untuned {N} vs {N};")
    for value, p in zip((sw["hysteresis (tuned)"], sw["plain (tuned)"], sw["hysteresis (untuned)"],
                         sw["plain (untuned)"]), printed):
        assert matches(value, p)
    assert sw["hysteresis (tuned)"] < 0.4 * sw["plain (tuned)"]  # "to a third"
    printed = quoted(text, r"\({N} vs {N}/s; the paper's untuned switch {N}, tuned filtered\s+{N}, "
                           r"tuned blend {N}\)")
    for name, p in zip(("hysteresis (tuned)", "plain (tuned)", "plain (paper)", "filtered (tuned)",
                        "blend (tuned)"), printed):
        assert matches(det[name]["switchings_per_s"], p), name
        assert det[name]["fell"] == 0.0
    (untuned_filter,) = quoted(text, r"switching untuned\*\* \({N}/s, τ_ζ 5 ms\)")
    assert matches(sw["filtered (untuned)"], untuned_filter)
    tau, eta, tuned_filter = quoted(text, r"shortened the filter to {N} ms and raised η\* to {N}, "
                                          r"and ended\s+at {N}/s")
    t = doc["tuned"]["filtered"]
    assert matches(1e3 * t["switching"]["indicator_time_constant"], tau)
    assert matches(t["eta_threshold"], eta) and matches(sw["filtered (tuned)"], tuned_filter)
    printed = quoted(text, r"under noise: {N} \(untuned\) and {N} \(tuned\) switchings/s\s+against "
                           r"the plain switch's {N} and {N}, with a slightly larger pitch "
                           r"oscillation \({N}°\s+tuned vs {N}°\)")
    for value, p in zip((sw["blend (untuned)"], sw["blend (tuned)"], sw["plain (untuned)"],
                         sw["plain (tuned)"], acc["blend (tuned)"]["pitch_oscillation_rms_deg_median"],
                         acc["plain (tuned)"]["pitch_oscillation_rms_deg_median"]), printed):
        assert matches(value, p)
    lo, hi = quoted(text, r"the switching drops to {N}–{N}/s")
    assert all(v["survival_rate"] == 1.0 for v in ideal.values())  # "every sample"
    rates = [v["switchings_per_s_mean"] for v in ideal.values()]
    assert matches(min(rates), lo) and matches(max(rates), hi)


def test_monte_carlo_run_and_quoted_cliffs_match_committed_results():
    text = section("monte_carlo")
    doc = json.loads((RESULTS / "monte_carlo" / "summary.json").read_text())
    config = doc["config"]  # "The default random scenario, longitudinal plant, float32, 8 s"
    assert (config["scenario"], config["seed"], config["dtype"], config["plant"],
            config["duration_s"]) == ("random", 0, "float32", "longitudinal", 8.0)
    samples, chunk, seed = quoted(text, r"\(`--samples {N} --chunk-size\s+{N} --seed {N}`\)")
    assert (doc["samples"], doc["chunk_size"], config["seed"]) == (int(samples), int(chunk), int(seed))
    surv = {n: c["survival_rate"] for n, c in doc["controllers"].items()}
    proposed, lo, hi = quoted(text, r"survives about {N} % of random surfaces against {N}–{N} %")
    assert matches(100 * surv["proposed"], proposed)
    assert matches(100 * min(surv["pid"], surv["mtte"]), lo)
    assert matches(100 * max(surv["pid"], surv["mtte"]), hi)
    # the sampled noise ranges against the tolerance table's mtte cliffs (tolerance.json)
    cliffs = json.loads((RESULTS / "sensor_tolerance" / "tolerance.json").read_text())["cliffs"]
    pitch, gyro, cpr = quoted(text, r"sensor-tolerance table \(mtte: {N} mrad, {N} rad/s, {N} "
                                    r"counts/rev\)")
    assert matches(1e3 * cliffs["pitch_noise"]["mtte"]["interpolated"], pitch)
    assert matches(cliffs["gyro_noise"]["mtte"]["interpolated"], gyro)
    assert matches(cliffs["encoder_cpr"]["mtte"]["interpolated"], cpr.replace(" ", ""))
    from twipjax.optimize.monte_carlo import Distributions

    d = Distributions()  # "the noise ranges reach at least twice past every cliff"
    assert d.pitch_noise[1] >= 2 * cliffs["pitch_noise"]["mtte"]["interpolated"]
    assert d.gyro_noise[1] >= 2 * cliffs["gyro_noise"]["mtte"]["interpolated"]
    assert d.encoder_cpr[0] <= cliffs["encoder_cpr"]["mtte"]["interpolated"] / 2


GAINS = re.compile(r"\[(−?[\d.]+), (−?[\d.]+), (−?[\d.]+), (−?[\d.]+)\]")


def _gains(cell: str) -> list[str]:
    return list(GAINS.fullmatch(cell.strip()).groups())


def test_tuning_table_and_figures_match_tune_summary_json():
    doc = json.loads((RESULTS / "tune" / "summary.json").read_text())
    default = json.loads((ROOT / "experiments" / "frozen_tuned" / "default.json").read_text())
    held = json.loads((RESULTS / "tune" / "heldout_frozen_default" / "summary.json").read_text())
    assert (doc["config"]["steps"], doc["config"]["batch"], doc["config"]["horizon_periods"]) == \
        (150, 32, 6000) and doc["held_out_distribution"]["samples"] == 1000
    assert held["config"]["controller_params_file"] == "experiments/frozen_tuned/default.json"
    assert (held["config"]["seed"], held["config"]["samples"], held["config"]["duration_s"]) == \
        (doc["held_out_distribution"]["seed"], 1000, doc["config"]["horizon_periods"] / 1000)
    rows = {r[0]: r[1:] for r in table_rows("| | paper defaults | gradient-tuned, this run")}
    runs = {"paper": doc["paper"], "tuned": doc["tuned"]}
    frozen_gains = [default["gains"][k] for k in ("K_P_theta", "K_D_theta", "K_P_v", "K_I_v")]
    for column, printed in zip(("paper", "tuned", "default"), rows["gains [K_Pθ, K_Dθ, K_Pv, K_Iv]"]):
        values = frozen_gains if column == "default" else runs[column]["gains"]
        assert all(matches(v, p) for v, p in zip(values, _gains(printed))), (column, printed)
    for column, printed in zip(("paper", "tuned", "default"), rows["η*, α"]):
        eta, alpha = (default["eta_threshold"], default["alpha"]) if column == "default" else \
            (runs[column]["eta_threshold"], runs[column]["alpha"])
        p_eta, p_alpha = printed.split(", ")
        assert matches(eta, p_eta) and matches(alpha, p_alpha), (column, printed)
    stats = {"paper": doc["held_out"]["paper"], "tuned": doc["held_out"]["tuned"],
             "default": held["controllers"]["proposed"]}
    for i, column in enumerate(("paper", "tuned", "default")):
        s = stats[column]
        rate, lo, hi = re.fullmatch(r"\**([\d.]+) \[([\d.]+), ([\d.]+)\]\**",
                                    rows["held-out survival (1000 samples, exact law)"][i]).groups()
        assert matches(s["survival_rate"], rate), column
        assert matches(s["survival_wilson95"][0], lo) and matches(s["survival_wilson95"][1], hi)
        rate, lo, hi = re.fullmatch(r"\**([\d.]+) \[([\d.]+), ([\d.]+)\]\**",
                                    rows["held-out task done (1000 samples, exact law)"][i]).groups()
        assert matches(s["task_rate"], rate), column
        assert matches(s["task_wilson95"][0], lo) and matches(s["task_wilson95"][1], hi)
        assert matches(s["tracking_rms_mps"]["q50"], rows["median tracking RMS (m/s)"][i]), column
        assert matches(s["max_abs_pitch_deg"]["q95"], rows["95th-percentile max \\|θ\\| (°)"][i])
    alone = json.loads((RESULTS / "tune" / "heldout_paper" / "summary.json").read_text())
    assert alone["config"]["controller_params_file"] is None
    assert {k: alone["config"][k] for k in ("seed", "samples", "duration_s")} == \
        {k: held["config"][k] for k in ("seed", "samples", "duration_s")}
    a = alone["controllers"]["proposed"]
    text = section("tuning")
    printed = quoted(text, r"gives the paper's law {N} \[{N}, {N}\],\s+median tracking {N} m/s and a "
                           r"95th-percentile lean of {N}°, against {N}, {N} and {N}°")
    expected = [a["survival_rate"], *a["survival_wilson95"], a["tracking_rms_mps"]["q50"],
                a["max_abs_pitch_deg"]["q95"], stats["paper"]["survival_rate"],
                stats["paper"]["tracking_rms_mps"]["q50"], stats["paper"]["max_abs_pitch_deg"]["q95"]]
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    mjx = rows["MJX, four paper scenarios (ideal sensors)"]
    for i, column in enumerate(("paper", "tuned")):
        runs_ = [r for r in doc["mjx"] if r["controller"] == column]
        assert len(runs_) == 4 and not any(r["fell"] for r in runs_)
        (peak,) = re.fullmatch(r"upright in all \(max \\\|θ\\\| ([\d.]+)°\)", mjx[i]).groups()
        assert matches(max(r["max_abs_pitch_deg"] for r in runs_), peak), column

    text = section("tuning")
    skipped, dropped = quoted(text, r"{N} steps skipped, {N} examples? dropped")
    assert (doc["skipped_steps"], doc["dropped_examples"]) == (int(skipped), int(dropped))
    smooth, exact = quoted(text, r"smooth loss {N}, exact {N}")
    assert matches(doc["relaxation_gap"]["smooth_loss"], smooth)
    assert matches(doc["relaxation_gap"]["exact_loss"], exact)
    bias = {(b["point"], b["direction"]): b for b in doc["gradient_bias_check"]}
    printed = quoted(text, r"at the tuned point {N} vs {N} along the gradient .*? and {N} vs {N} "
                           r"along a random direction .*? at the paper's point {N} vs {N} and "
                           r"{N} vs {N}")
    expected = [bias[(p, d)][k] for p in ("tuned", "paper init") for d in ("gradient", "random")
                for k in ("pathwise", "zeroth_order_exact")]
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    budget, popsize, cma, grad, paper = quoted(
        text, r"\({N} M simulated env-steps, population {N}\) reached about the\s+same exact "
              r"loss on a separate 16-example monitor batch: {N} against {N} for the gradient\s+"
              r"run and {N} for the paper's point")
    assert matches(doc["cma_es_history"][-1]["env_steps"] / 1e6, budget)
    assert int(popsize) == 6
    m = doc["monitor_exact_loss"]
    assert matches(m["cma_es_best"], cma) and matches(m["gradient_tuned"], grad)
    assert matches(m["paper_init"], paper)
    # the page calls it a tie: within 1 % of each other on the 16-example monitor batch
    assert abs(m["cma_es_best"] - m["gradient_tuned"]) < 0.01 * m["gradient_tuned"]
    assert "i.e. a tie" in text
    assert stats["default"]["survived"] == 1000  # "still survives every held-out sample"


def test_adaptive_threshold_figures_match_results_json():
    doc = json.loads((RESULTS / "adaptive_threshold" / "results.json").read_text())
    chatter = json.loads((RESULTS / "chattering" / "results.json").read_text())
    text = section(BEYOND)
    text = text[text.index("## A friction-adaptive threshold"):text.index("## Worst-case surfaces")]
    mc = doc["monte_carlo"]
    acc, rnd = mc["acceleration"], mc["random"]
    assert doc["tuned"]["plain"] == chatter["tuned"]["plain"]  # "resuming the plain variant"
    t = doc["tuned"]["adaptive"]
    eta, k_mu, k_a = quoted(text, r"Learned by gradient \(40 steps\): η\* {N}, k_μ {N},\s+k_a {N}")
    assert doc["config"]["steps"] == 40
    assert matches(t["eta_threshold"], eta) and matches(t["switching"]["friction_gain"], k_mu)
    assert matches(t["switching"]["demand_gain"], k_a)
    (fixed,) = quoted(text, r"budget,\s+η\* {N}\)")
    assert matches(doc["tuned"]["plain"]["eta_threshold"], fixed)

    def cell(r):
        return [r["survival_rate"], *r["survival_wilson95"]]

    printed = quoted(text, r"survival\s+{N} \[{N}, {N}\] vs {N} \[{N}, {N}\] on the acceleration "
                           r"profile, {N} \[{N}, {N}\]\s+vs {N} \[{N}, {N}\] on the random scenario, "
                           r"and {N} vs {N} switchings/s")
    expected = (cell(acc["adaptive (tuned)"]) + cell(acc["plain (tuned)"])
                + cell(rnd["adaptive (tuned)"]) + cell(rnd["plain (tuned)"])
                + [acc["adaptive (tuned)"]["switchings_per_s_mean"],
                   acc["plain (tuned)"]["switchings_per_s_mean"]])
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    # "now outside the intervals"
    assert acc["adaptive (tuned)"]["survival_wilson95"][1] < acc["plain (tuned)"]["survival_wilson95"][0]
    rate, lo, hi = quoted(text, r"worse still,\s+{N} \[{N}, {N}\]")
    assert all(matches(v, p) for v, p in zip(cell(acc["adaptive (untuned)"]), (rate, lo, hi)))
    from twipjax.optimize import switching

    untuned = switching.variant("adaptive").switching
    (gain,) = quoted(text, r"untuned \(k_μ = k_a = {N}\)")
    assert matches(untuned.friction_gain, gain) and matches(untuned.demand_gain, gain)
    assert all(r["survival_rate"] == 1.0 for r in mc["acceleration, ideal sensors"].values())
    lo, hi = quoted(text, r"every μ_k from\s+{N} to {N} on the paper's acceleration and "
                          r"deceleration layouts")
    fell = doc["fell_vs_mu_k_paper_layouts"]
    assert set(fell) == {"acceleration", "deceleration"}
    for per in fell.values():
        for law in per.values():
            mus = sorted(float(m) for m in law)
            assert not any(law.values()) and matches(mus[0], lo) and matches(mus[-1], hi)
    printed = quoted(text, r"survive {N} and {N} here but {N} and {N} in the chattering table")
    expected = [acc["plain (untuned)"]["survival_rate"], acc["plain (tuned)"]["survival_rate"],
                chatter["monte_carlo"]["acceleration"]["plain (untuned)"]["survival_rate"],
                chatter["monte_carlo"]["acceleration"]["plain (tuned)"]["survival_rate"]]
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    shipped = json.loads((ROOT / "experiments" / "frozen_variants" / "adaptive.json").read_text())
    assert shipped["eta_threshold"] == t["eta_threshold"]
    assert shipped["switching"]["friction_gain"] == t["switching"]["friction_gain"]


def test_worst_case_tables_match_results_json():
    doc = json.loads((RESULTS / "worst_case" / "results.json").read_text())
    assert (doc["config"]["starts"], doc["config"]["steps"]) == (12, 20)  # the page's command
    names = doc["config"]["controllers"]
    rows = table_rows("| scenario | pid | mtte | proposed |", after="## Worst-case surfaces")
    assert [r[0] for r in rows] == list(doc["smallest_mu_k"])
    for scenario, *cells in rows:
        for name, cell in zip(names, cells):
            value = doc["smallest_mu_k"][scenario][name]["smallest_mu_k_all_above_survive"]
            printed = cell.split(" ")[0]
            assert (value is None) if printed == "none" else matches(value, printed), (scenario, name)
    rows = table_rows("| scenario | controller | adversary falls / rollouts |")
    adv = doc["adversary"]
    assert sorted((r[0], r[1]) for r in rows) == sorted((s, n) for s in adv for n in adv[s])
    for scenario, name, ours, same, wall, layout in rows:
        r = adv[scenario][name]
        for key, cell in (("adversary", ours), ("random_same_rollouts", same),
                          ("random_same_wall_time", wall)):
            falls, rollouts = cell.split(" / ")
            assert (int(falls), int(rollouts)) == (r[key]["falls"], r[key]["rollouts"]), (
                scenario, name, key)
        w = r["adversary"]["worst"][0]
        start, length, mu, fell, full = re.fullmatch(
            r"([\d.]+) m, ([\d.]+) m, ([\d.]+): (falls|upright) \(full model: (falls|upright)\)",
            layout).groups()
        assert matches(w["patch_start_m"], start) and matches(w["patch_length_m"], length)
        assert matches(w["mu_k"], mu)
        assert (fell == "falls") == w["fell_longitudinal"] and (full == "falls") == w["fell_full_model"]
    text = section(BEYOND)
    text = text[text.index("## Worst-case surfaces"):]
    pid = [adv[s]["pid"] for s in ("acceleration", "deceleration")]
    acc, dec, theirs = quoted(text, r"per rollout it found {N} pid\s+falls \(acceleration\) and {N} "
                                    r"\(deceleration\) against random search's {N} in each")
    assert [r["adversary"]["falls"] for r in pid] == [int(acc), int(dec)]
    assert all(r["random_same_rollouts"]["falls"] == int(theirs) for r in pid)
    lo, hi = quoted(text, r"took the wall time of {N}–{N} exact rollouts")
    ratios = [r["random_same_wall_time"]["rollouts"] / r["adversary"]["rollouts"]
              for per in adv.values() for r in per.values()]
    assert matches(min(ratios), lo) and matches(max(ratios), hi)
    lo, hi = quoted(text, r"random search hits it in {N}–{N} % of its draws")
    shares = [100 * r[k]["falls"] / r[k]["rollouts"] for r in pid
              for k in ("random_same_rollouts", "random_same_wall_time")]
    assert matches(min(shares), lo) and matches(max(shares), hi)
    acc, dec = quoted(text, r"never went below μ_k {N} \(acceleration\) and {N} \(deceleration\)")
    assert matches(pid[0]["adversary"]["min_mu_k_visited"], acc)
    assert matches(pid[1]["adversary"]["min_mu_k_visited"], dec)
    (box,) = quoted(text, r"down to the box's μ_k {N}")
    assert matches(doc["config"]["box"]["mu_k"][0], box)
    assert all(r["adversary"]["falls"] == r["random_same_wall_time"]["falls"] == 0
               for s in adv for n, r in adv[s].items() if n != "pid")  # "neither search found"


def test_yaw_gain_figures_match_tune_full_and_yaw_heldout_json():
    doc = json.loads((RESULTS / "tune_full" / "summary.json").read_text())
    held = json.loads((RESULTS / "yaw_gains_heldout" / "summary.json").read_text())
    text = section("tuning", "## Results: the yaw gains on the full plant")
    steps, batch = quoted(text, r"`tune.py --plant\s+full --steps {N} --batch {N}`")
    assert (doc["config"]["plant"], doc["config"]["steps"], doc["config"]["batch"]) == \
        ("full", int(steps), int(batch))
    skipped, dropped = quoted(text, r"float32; {N} skipped\s+steps, {N} dropped examples")
    assert (doc["skipped_steps"], doc["dropped_examples"]) == (int(skipped), int(dropped))
    printed = quoted(text, r"from the paper's \({N}, {N}\) to \*\*\({N}, {N}\)\*\* \(and the gains to "
                           r"\({N}, {N}, {N},\s+{N}\), η\* {N}, α {N}; exact monitor loss {N} → {N}, "
                           r"CMA-ES with the same budget\s+{N}\)")
    t, m = doc["tuned"], doc["monitor_exact_loss"]
    expected = [*doc["paper"]["yaw_gains"], *t["yaw_gains"], *t["gains"], t["eta_threshold"],
                t["alpha"], m["paper_init"], m["gradient_tuned"], m["cma_es_best"]]
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    frozen = json.loads((RESULTS / "tune_full" / "frozen_controller.json").read_text())
    assert [frozen["gains"]["K_P_yaw"], frozen["gains"]["K_I_yaw"]] == t["yaw_gains"]
    assert held["config"]["frozen"] == "experiments/results/tune_full/frozen_controller.json"
    assert (held["config"]["samples"], held["config"]["seed"], held["config"]["duration_s"]) == \
        (1024, 2000, 8.0) and held["config"]["distributions"]["one_wheel_prob"] == 1.0
    c = held["controllers"]
    printed = quoted(text, r"the paper's law {N}\s+\[{N}, {N}\] \(max \|θ\| q95 {N}°\), the tuned law "
                           r"{N} \[{N}, {N}\] \({N}°\), the\s+tuned law with the paper's yaw gains "
                           r"{N} \[{N}, {N}\] \({N}°\)")
    expected = [x for n in ("paper", "tuned", "tuned_paper_yaw_gains")
                for x in (c[n]["survival_rate"], *c[n]["survival_wilson95"],
                          c[n]["max_abs_pitch_deg"]["q95"])]
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    h = doc["held_out"]
    assert doc["held_out_distribution"] == {"plant": "full", "one_wheel_prob": 1.0, "seed": 1000,
                                            "samples": 1000}
    printed = quoted(text, r"the paper's law at {N}\s+\[{N}, {N}\], the tuned law at {N} \[{N}, {N}\] "
                           r"and the tuned law with the paper's yaw\s+gains at {N}")
    expected = [h["paper"]["survival_rate"], *h["paper"]["survival_wilson95"],
                h["tuned"]["survival_rate"], *h["tuned"]["survival_wilson95"],
                h["tuned_paper_yaw_gains"]["survival_rate"]]
    assert all(matches(v, p) for v, p in zip(expected, printed)), printed
    paper_peak, tuned_peak = quoted(text, r"upright for both laws \(max \|θ\| {N}° and\s+{N}°\)")
    for column, peak in (("paper", paper_peak), ("tuned", tuned_peak)):
        runs = [r for r in doc["mjx"] if r["controller"] == column]
        assert len(runs) == 4 and not any(r["fell"] for r in runs)
        assert matches(max(r["max_abs_pitch_deg"] for r in runs), peak)


def test_robot_parameter_table_is_paper_robot():
    """The defaults table of the models page prints ``paper_robot()``'s values."""
    from twipjax.dynamics.params import paper_robot

    robot = paper_robot()
    rows = {r[0]: r[1] for r in table_rows("| field | value | reasoning |")}
    fields = {"`I_pitch` (I₂)": ["I_pitch"], "`I_roll`, `I_yaw`": ["I_roll", "I_yaw"],
              "`J_wheel` (J_W)": ["J_wheel"], "`K_wheel`": ["K_wheel"], "`track`": ["track"],
              "`torque_max`": ["torque_max"], "`g`": ["g"]}
    assert set(rows) == set(fields)
    for label, names in fields.items():
        printed = re.findall(NUMBER, rows[label])
        assert len(printed) == len(names), (label, printed)
        for name, p in zip(names, printed):
            assert matches(getattr(robot, name), p), (label, name, p)
    text = section("models")
    table2 = quoted(text, r"\(m_B {N} kg, m_W {N} kg, l {N} m, l_IMU {N} m,\s+r {N} m, ω̇_max {N} "
                          r"rad/s²\)")
    for name, p in zip(("m_body", "m_wheel", "l", "l_imu", "r", "wheel_acc_max"), table2):
        assert matches(getattr(robot, name), p), (name, p)


def test_scenario_table_matches_the_scenarios(paper_grid_run):
    """The reproduction page's scenario table: the ice spans and the step of
    ``outcomes.json``'s configuration, and the step's edge time and flight of the ideal run."""
    import numpy as np

    from twipjax.scenarios import STEP_HEIGHT

    doc = json.loads((RESULTS / "reproduce_paper" / "outcomes.json").read_text())
    scen = doc["configuration"]["scenarios"]
    rows = {r[0].strip("`"): r[1:] for r in table_rows("| scenario | surface | reference |")}
    assert set(rows) == set(scen)
    for name in ("acceleration", "deceleration"):
        (a, b, lane), = scen[name]["ice"]
        lo, hi = re.search(r"ice ([\d.]+)–([\d.]+) m", rows[name][0]).groups()
        assert (float(lo), float(hi), lane) == (a, b, "both")
    assert scen["solo_wheel"]["ice"] == [[1.0, 4.0, "left"]] and "left wheel only" in rows[
        "solo_wheel"][0]
    height, edge, reached, flight = quoted(rows["step_down"][0], r"a {N} m step at {N} m "
                                                                 r"\(reached at {N} s, {N} ms airborne\)")
    assert matches(STEP_HEIGHT, height) and matches(scen["step_down"]["step_x"], edge)
    cases, _, traj = paper_grid_run
    i = cases.index(("step_down", "proposed"))
    t = np.asarray(traj.t[i])
    air = np.flatnonzero(np.asarray(traj.normal_force[i]) <= 0)
    assert matches(t[np.argmax(np.asarray(traj.x[i]) >= float(edge))], reached)
    assert int(flight) == len(air) and air[-1] - air[0] + 1 == len(air)  # one flight
