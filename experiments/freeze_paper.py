"""Write the paper's controller as a frozen, robot-side JSON file.

    python experiments/freeze_paper.py --out DIR [--mode proposed] [--robot robot.json]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import git_commit, load_robot  # noqa: E402

from twipjax.control.frozen import FrozenConfig, FrozenController, paper_config  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--mode", default="proposed", choices=("pid", "mtte", "proposed"))
    ap.add_argument("--robot", default=None)
    args = ap.parse_args(argv)
    config = paper_config(args.mode, load_robot(args.robot))
    doc = config.to_dict()
    doc["provenance"]["git_commit"] = git_commit()
    ctrl = FrozenController(FrozenConfig.from_dict(doc))
    path = ctrl.save(args.out / "frozen_controller.json")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
