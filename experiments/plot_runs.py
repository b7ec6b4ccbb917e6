"""Learning curves of several training runs side by side (the lever study of docs/training.md).

    python -m experiments.plot_runs --run baseline=runs/B --run full=runs/C --png curves.png [--json rows.json]

Each ``LABEL=WORKDIR`` is a training run's folder (its metrics.jsonl). Panels: the training coarse precision and
circle loss (moving means over ``--window`` steps; in a run's first epoch every pair is new, so these are
held-out numbers), the fine losses, and the validation rows (coarse precision - also on the turned pairs of
``train.val_rotated`` - and registration recall where measured). ``--json`` writes the plotted numbers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.common import (
    add_verbose_arg,
    check_output_file,
    command,
    labelled_path,
    lazy,
    positive_int,
    write_json,
)

matplotlib, plt = lazy("matplotlib"), lazy("matplotlib.pyplot")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.plot_runs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=labelled_path("WORKDIR"), action="append", required=True, metavar="LABEL=WORKDIR",
                   help="a training run (repeatable)")
    p.add_argument("--png", type=Path, required=True, help="the picture to write")
    p.add_argument("--json", type=Path, help="also write the plotted numbers")
    p.add_argument("--window", type=positive_int, default=50, help="moving-mean window in steps (default 50)")
    add_verbose_arg(p)
    return p


def read_rows(workdir: Path) -> tuple[list[dict], list[dict]]:
    """(training rows, validation rows) of a run's metrics.jsonl."""
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        raise SystemExit(f"--run {workdir}: no metrics.jsonl (not a training run's folder)")
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("kind") == "train"], [r for r in rows if r.get("kind") == "val"]


def moving_mean(steps: list[int], values: list[float], window: int) -> tuple[list[int], list[float]]:
    """Means of consecutive blocks of ``window`` values, at each block's last step."""
    out_s, out_v = [], []
    for a in range(0, len(values) - window + 1, window):
        out_s.append(steps[a + window - 1])
        out_v.append(sum(values[a:a + window]) / window)
    return out_s, out_v


@command
def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    check_output_file(args.png, "--png")
    check_output_file(args.json, "--json")
    matplotlib.use("Agg")
    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    out: dict = {}
    for label, folder in args.run:
        train, val = read_rows(folder)
        steps = [r["step"] for r in train]
        curves = {k: moving_mean(steps, [r[k] for r in train], args.window)
                  for k in ("coarse_precision", "circle", "mbm", "overlap")}
        (line,) = axes[0].plot(*curves["coarse_precision"], label=label)
        axes[1].plot(*curves["circle"], color=line.get_color(), label=f"{label} circle")
        axes[2].plot(*curves["mbm"], color=line.get_color(), label=f"{label} mbm")
        axes[2].plot(*curves["overlap"], color=line.get_color(), ls="--", label=f"{label} overlap")
        if val:
            vs = [r["step"] for r in val]
            axes[3].plot(vs, [r["coarse_precision"] for r in val], "o-", color=line.get_color(),
                         label=f"{label} coarse precision")
            if any("rot_coarse_precision" in r for r in val):  # train.val_rotated: the turned pairs
                axes[3].plot(vs, [r.get("rot_coarse_precision", float("nan")) for r in val], "s--",
                             color=line.get_color(), label=f"{label} coarse precision, turned pairs")
            if any("rr" in r for r in val):
                axes[3].plot(vs, [r.get("rr", float("nan")) for r in val], "^:", color=line.get_color(),
                             label=f"{label} RR")
        out[label] = {"workdir": str(folder), "train": {k: {"steps": s, "values": v} for k, (s, v) in curves.items()},
                      "val": val}
    titles = (f"training coarse precision ({args.window}-step means)", "training circle loss",
              "training fine losses (solid mbm, dashed overlap)", "validation")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.png, dpi=110)
    plt.close(fig)
    print(f"wrote {args.png}")
    if args.json is not None:
        write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
