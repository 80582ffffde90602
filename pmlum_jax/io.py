"""Small file-system helpers shared by the library and the command line."""

from __future__ import annotations

import datetime as _dt
from pathlib import Path


def new_out_dir(prefix: str) -> Path:
    """A fresh output folder name ``results/<prefix>-<timestamp>`` (not created)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return Path("results") / f"{prefix}-{stamp}"
