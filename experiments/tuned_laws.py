"""Tuned user laws read from their committed frozen files, for ``--controller tuned_laws:NAME``.

The experiment scripts put ``experiments/`` on ``sys.path``, so ``--controller
tuned_laws:tuned_residual`` names the residual law that ``tune.py --controller
twipjax.control.residual:RESIDUAL`` tuned and froze into ``TUNED_RESIDUAL_FILE``. File reading
lives here, outside the library.
"""

from __future__ import annotations

from pathlib import Path

from twipjax.control.frozen import FrozenController
from twipjax.control.residual import residual_from_frozen

TUNED_RESIDUAL_FILE = Path(__file__).parent / "results" / "tune_residual" / "frozen_controller.json"
"""The committed tuned residual (``tune.py --controller twipjax.control.residual:RESIDUAL``)."""


def tuned_residual(path: str | Path = TUNED_RESIDUAL_FILE):
    """The tuned residual law of the frozen file ``path`` (``ValueError`` if it is absent)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no tuned residual (run python experiments/tune.py --out "
                         f"{path.parent} --controller twipjax.control.residual:RESIDUAL)")
    law = residual_from_frozen(FrozenController.load(path).config)
    return law.replace(name="residual_tuned")
