"""Export a frozen controller as header-only C99.

    python experiments/export_c.py frozen_controller.json --out DIR

Writes ``DIR/twip_controller.h`` (see :mod:`twipjax.control.c_export`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from twipjax.control.c_export import c_header
from twipjax.control.frozen import FrozenController
from twipjax.jsonio import atomic_write_text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("frozen", type=Path, help="frozen_controller.json")
    ap.add_argument("--out", required=True, type=Path)
    args = ap.parse_args(argv)
    ctrl = FrozenController.load(args.frozen)
    path = atomic_write_text(args.out / "twip_controller.h", c_header(ctrl.config))
    print(f"wrote {path} (mode {ctrl.config.mode})")


if __name__ == "__main__":
    main()
