"""The training curves of a run (``curves.png``) from its ``metrics.jsonl``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def plot_curves(log_path, png_path) -> None:
    """Training curves (total and per-term losses per step, validation per epoch) from the JSONL log."""
    import matplotlib  # deferred: slow to import, only for the plot

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: slow

    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines() if line.strip()]
    train = [r for r in rows if r.get("kind") == "train"]
    val = [r for r in rows if r.get("kind") == "val"]
    if not train:
        return
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["step"] for r in train]
    for key in ("loss", "circle", "pgm", "mbm", "overlap", "fine_circle"):
        if any(r.get(key) for r in train):  # a term that is off stays 0 and is left out
            axes[0].plot(steps, [r.get(key, np.nan) for r in train], label=key, lw=1)
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("loss")
    axes[0].set_title("training losses")
    axes[0].legend()
    if val:
        vs = [r["step"] for r in val]
        axes[1].plot(vs, [r["loss"] for r in val], "o-", label="val loss")
        axes[1].plot(vs, [r["coarse_precision"] for r in val], "s-", label="val coarse precision")
        if any("rr" in r for r in val):
            axes[1].plot(vs, [r.get("rr", np.nan) for r in val], "^-", label="val registration recall")
        axes[1].legend()
    axes[1].set_xlabel("step")
    axes[1].set_title("validation")
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
