"""The short training run that both resume tests (one process, two processes) compare against, and its helpers.

Preset ``test`` on the tiny synthetic dataset: 6 training pairs in batches of 2 (sequential grouping), so 3 steps an
epoch; 4 steps in all, with a validation on 3 pairs after step 3 and checkpoints at steps 2, 3 and 4. One run of it
(1 process x 2 CPU devices) is made once per session (``uninterrupted_run`` in conftest): a training run costs about
a minute on 2 cores, and the killed-and-resumed runs of both tests must reproduce its every row.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TRAIN_ARGS = ["--preset", "test", "--no-progress", "--workers", "0", "--epochs", "2", "--val-pairs", "3",
              "--val-rr-pairs", "0", "--no-eval", "--set", "train.batch_size=2", "--set", "train.checkpoint_every=2",
              "--set", "train.grouping=sequential", "--max-steps", "4"]
LOSS_KEYS = ("loss", "circle", "pgm", "mbm", "overlap")


def start_training(args, env, base=TRAIN_ARGS) -> subprocess.Popen:
    """``train_3dmatch`` with ``base`` (:data:`TRAIN_ARGS`) and ``args``, its output piped.

    (No ``preexec_fn``: it makes subprocess fork, and JAX, running in this process, warns at a fork; a suite
    started with SIGINT ignored passes that on, so the Ctrl-C test needs a shell that delivers it.)"""
    return subprocess.Popen([sys.executable, "-m", "experiments.train_3dmatch", *base, *args], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 600) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err


def metric_rows(workdir: Path) -> list[dict]:
    return [json.loads(r) for r in (workdir / "metrics.jsonl").read_text().splitlines() if r.strip()]


def assert_same_losses(rows: list[dict], reference: list[dict]) -> None:
    """Every row (training and validation) of ``rows`` equals the reference's to 1e-5."""
    assert [(r["kind"], r["step"]) for r in rows] == [(r["kind"], r["step"]) for r in reference]
    for x, y in zip(reference, rows, strict=True):
        for key in LOSS_KEYS:
            assert y[key] == pytest.approx(x[key], rel=1e-5, abs=1e-7), (x["kind"], x["step"], key)
