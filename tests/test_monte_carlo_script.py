"""experiments/monte_carlo.py in-process: chunk sizing, live vs final survival, summary fields."""

import importlib.util
import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("experiments_monte_carlo",
                                               ROOT / "experiments" / "monte_carlo.py")
script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(script)

NAMES = ["pid", "mtte", "proposed"]
SAMPLES = 40
# |initial pitch| beyond the 50° fall angle fails at once: survivors and failures in 0.3 s.
BASE = ["--duration", "0.3", "--seed", "3", "--no-figures", "--x64",
        "--set", "initial_pitch_deg=[-60,60]"]


@pytest.fixture(autouse=True)
def keep_x64():
    """main() sets jax_enable_x64 from --x64; restore the session's setting (conftest: True)."""
    before = jax.config.read("jax_enable_x64")
    yield
    jax.config.update("jax_enable_x64", before)


class RecordingBar(tqdm):
    """tqdm that records every live postfix the script shows."""

    postfixes: list = []

    def set_postfix(self, ordered_dict=None, refresh=True, **kwargs):
        RecordingBar.postfixes.append({**(ordered_dict or {}), **kwargs})
        super().set_postfix(ordered_dict, refresh=refresh, **kwargs)


@pytest.fixture
def bar(monkeypatch):
    RecordingBar.postfixes = []
    monkeypatch.setattr(script, "tqdm", RecordingBar)
    return RecordingBar


@pytest.fixture(autouse=True)
def chunk_sizes(monkeypatch):
    """The number of samples each traced chunk function receives. Every sample with an index
    >= SAMPLES (the padding of a SAMPLES run) is marked fallen, so counting the padding would
    lower the survival figures whatever the dynamics."""
    sizes = []
    original = script.mc.run_chunk

    def recording(indices, *args, **kwargs):
        sizes.append(int(indices.shape[0]))
        params, outcomes = original(indices, *args, **kwargs)
        return params, outcomes._replace(fell=outcomes.fell | (indices >= SAMPLES)[:, None])

    monkeypatch.setattr(script.mc, "run_chunk", recording)
    return sizes


def run(out, *extra):
    script.main(["--samples", str(SAMPLES), "--out", str(out), *BASE, *extra])


def summary_of(out):
    return json.loads((out / "summary.json").read_text())


def assert_live_equals_final(postfix, summary, printed):
    assert postfix["n"] == SAMPLES
    for name in NAMES:  # the live "survival/task done" of each law, and the printed summary
        rate = summary["controllers"][name]["survival_rate"]
        task = summary["controllers"][name]["task_rate"]
        assert postfix[name] == f"{rate:.3f}/{task:.3f}", (name, postfix, rate, task)
        line = re.search(rf"^{name}\s+survival (\S+) .* task done (\S+)", printed, re.M)
        assert line and line.group(1) == f"{rate:.4f}", (name, printed)
        assert line.group(2) == f"{task:.4f}", (name, printed)


@pytest.mark.parametrize("samples,chunk_size,devices,expected", [
    (100, 4096, 1, (128, 128, 1)),  # the lane multiple, not 4096
    (100, 4096, 4, (32, 128, 1)),
    (5000, 4096, 1, (4096, 4096, 2)),
    (40, 4096, 1, (64, 64, 1)),
    (40, 16, 1, (32, 32, 2)),
    (40, 12, 4, (32, 128, 1)),
    (1, 4096, 1, (32, 32, 1)),
    (4096, 4096, 8, (512, 4096, 1)),
    (5000, 1000, 3, (352, 1056, 5)),
    (64, 64, 2, (32, 64, 1)),
])
def test_chunk_layout(samples, chunk_size, devices, expected):
    assert script.chunk_layout(samples, chunk_size, devices, 32) == expected


def test_chunk_layout_is_the_smallest_lane_multiple_covering_the_request():
    for samples in (1, 31, 32, 33, 100, 1000, 5000):
        for chunk_size in (1, 12, 32, 100, 4096):
            for devices in (1, 2, 3, 4, 8):
                per_device, chunk, n_chunks = script.chunk_layout(samples, chunk_size, devices)
                requested = min(samples, chunk_size)
                assert per_device % script.LANES == 0 and chunk == per_device * devices
                assert requested <= chunk < requested + script.LANES * devices
                assert (n_chunks - 1) * chunk < samples <= n_chunks * chunk
    with pytest.raises(ValueError):
        script.chunk_layout(0, 4096, 1)


def test_small_run_simulates_only_the_lane_padded_request(tmp_path, chunk_sizes, bar, capsys):
    out = tmp_path / "small"
    run(out)  # default --chunk-size 4096
    assert chunk_sizes == [64]  # one trace, of 64 samples (2 lanes), not 4096
    s = summary_of(out)
    assert s["samples"] == 40 and s["simulated_samples"] == 64
    assert s["chunk_size"] == 64 and s["chunks"] == 1
    assert s["steps"] == 300  # 0.3 s / the controllers' 1 ms
    assert s["env_steps"] == 64 * len(NAMES) * 300
    assert all(c["samples"] == 40 for c in s["controllers"].values())
    with np.load(out / "samples.npz") as z:
        assert z["out_fell"].shape == (40, len(NAMES))
    assert json.loads((out / "run.json").read_text())["layout"]["chunk_size"] == 64
    assert_live_equals_final(bar.postfixes[-1], s, capsys.readouterr().out)


def test_steps_follow_the_controllers_dt(tmp_path, monkeypatch, chunk_sizes):
    original = script.paper_controller
    monkeypatch.setattr(script, "paper_controller",
                        lambda name, model=None: original(name, model=model)._replace(dt=2e-3))
    out = tmp_path / "dt"
    run(out, "--controllers", "pid")
    s = summary_of(out)
    assert chunk_sizes == [64]
    assert s["steps"] == 150 and s["env_steps"] == 64 * 1 * 150


def test_live_survival_equals_summary_when_padding_is_dropped(tmp_path, bar, capsys):
    out = tmp_path / "padded"
    run(out, "--chunk-size", "16")  # 2 chunks of 32: the last 24 samples are padding
    s = summary_of(out)
    assert s["samples"] == 40 and s["simulated_samples"] == 64 and s["chunks"] == 2
    assert [p["n"] for p in bar.postfixes] == [32, 40]
    assert_live_equals_final(bar.postfixes[-1], s, capsys.readouterr().out)
    # the padding (all fallen, see chunk_sizes) would have changed the figures had it counted
    rates = [s["controllers"][n]["survival_rate"] for n in NAMES]
    assert all(r > 0 for r in rates), rates
    ok = []
    for i in range(2):
        with np.load(out / "chunks" / f"chunk_{i:06d}.npz") as z:
            ok.append(~(z["out_fell"] | z["out_diverged"]))
    with_padding = np.concatenate(ok).mean(axis=0)
    assert all(f"{a:.3f}" != f"{b:.3f}" for a, b in zip(with_padding, rates)), (with_padding, rates)


def test_live_survival_equals_summary_after_resume(tmp_path, bar, capsys):
    out = tmp_path / "resumed"
    run(out, "--chunk-size", "16", "--max-chunks", "1")
    assert "run again to resume" in capsys.readouterr().out
    assert not (out / "summary.json").exists()
    assert [p["n"] for p in bar.postfixes] == [32]

    # a different chunk size would misplace the chunk files: refused before any simulation
    with pytest.raises(SystemExit, match=r"holds chunks of 32 samples.*chunk is 64 samples"):
        run(out, "--chunk-size", "64")
    manifest = out / "run.json"
    doc = json.loads(manifest.read_text())
    # a run.json of an older twipjax (no layout, no checksum) cannot be trusted: refused
    legacy = {k: v for k, v in doc.items() if k not in ("layout", "sha256")}
    manifest.write_text(json.dumps(legacy))
    with pytest.raises(SystemExit, match=r"run\.json: no checksum.*use another --out"):
        run(out, "--chunk-size", "64")
    manifest.write_text(json.dumps(doc))

    bar.postfixes.clear()
    capsys.readouterr()
    run(out, "--chunk-size", "16")
    s = summary_of(out)
    # the reloaded chunk's figures first, then the new chunk's: 32 and 40 samples counted
    assert [p["n"] for p in bar.postfixes] == [32, 40]
    assert_live_equals_final(bar.postfixes[-1], s, capsys.readouterr().out)
    assert s["samples"] == 40 and s["simulated_samples"] == 64
    assert s["env_steps"] == 32 * len(NAMES) * 300  # this invocation simulated one chunk
    fresh = tmp_path / "fresh"
    run(fresh, "--chunk-size", "16")
    with np.load(out / "samples.npz") as a, np.load(fresh / "samples.npz") as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
