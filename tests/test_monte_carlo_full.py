"""experiments/monte_carlo.py --plant full: one-wheel ice is on by default for the full plant."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("experiments_monte_carlo_full",
                                               ROOT / "experiments" / "monte_carlo.py")
script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(script)


def resolved(*extra):
    config, dist, _, _ = script.resolve(script.parse_args(["--samples", "8", "--out", "unused",
                                                           *extra]))
    return config, dist


def test_full_plant_puts_ice_under_one_wheel_by_default():
    config, dist = resolved("--plant", "full")
    assert config["plant"] == "full" and dist.one_wheel_prob == script.mc.FULL_PLANT_ONE_WHEEL_PROB == 0.5
    assert config["distributions"]["one_wheel_prob"] == 0.5  # recorded in the configuration
    config, dist = resolved("--plant", "full", "--set", "one_wheel_prob=0")
    assert dist.one_wheel_prob == 0.0  # an explicit setting wins
    config, dist = resolved()
    assert config["plant"] == "longitudinal" and dist.one_wheel_prob == 0.0
    config, dist = resolved("--set", "one_wheel_prob=0.25")  # one-wheel ice selects the full plant
    assert config["plant"] == "full" and dist.one_wheel_prob == 0.25
    with pytest.raises(ValueError, match="needs --plant full"):
        resolved("--plant", "longitudinal", "--set", "one_wheel_prob=0.25")
