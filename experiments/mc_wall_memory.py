"""experiments/monte_carlo.py in-process, then its wall time and the device's peak memory.

    python experiments/mc_wall_memory.py OUT_DIR [monte_carlo.py arguments ...]

writes ``OUT_DIR/wall_and_memory.json`` beside the study (``jax`` memory_stats of device 0).
"""
import json
import runpy
import sys
import time
from pathlib import Path

import jax

out = sys.argv[1]
args = sys.argv[2:]
script = str(Path(__file__).parent / "monte_carlo.py")
sys.argv = [script, "--out", out, *args]
t0 = time.time()
runpy.run_path(script, run_name="__main__")
wall = time.time() - t0
stats = jax.local_devices()[0].memory_stats() or {}
doc = {"wall_s": wall, "peak_bytes_in_use": stats.get("peak_bytes_in_use"),
       "bytes_limit": stats.get("bytes_limit"), "device": jax.local_devices()[0].device_kind,
       "argv": sys.argv}
print(json.dumps(doc))
with open(f"{out}/wall_and_memory.json", "w") as f:
    json.dump(doc, f, indent=1)
