"""Where the optional shared data (real 3DMatch/KITTI samples, solver problems) lives."""

from __future__ import annotations

import os
from pathlib import Path


def shared_data_dir() -> Path | None:
    """``$GMONET_SHARED_DATA`` or ``<repo>/../shared/data``; None when neither exists."""
    env = os.environ.get("GMONET_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[1].parent / "shared" / "data")
    for c in candidates:
        if c.is_dir():
            return c
    return None
