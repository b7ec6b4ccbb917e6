"""Registration recall against the number of sampled points (paper Table I), one line per method, from
``eval_3dmatch --json`` files.

    python -m experiments.plot_samples --run "GMONet=gm_3dmatch.json" --run "FPFH=fpfh_3dmatch.json" \\
        --run "GMONet=gm_3dlomatch.json" --run "FPFH=fpfh_3dlomatch.json" --png docs/rr_vs_samples.png

Each ``--run LABEL=PATH`` is one evaluation (one method on one benchmark, any sample counts and seeds); runs
of the same benchmark share a panel. Prints the RR table (mean over seeds, with the spread over seeds when
there are several) and, with ``--json``, writes it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.common import add_verbose_arg, check_output_file, command, labelled_path, lazy
from gmonet_jax.errors import InputError, require_file

matplotlib, plt = lazy("matplotlib"), lazy("matplotlib.pyplot")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.plot_samples", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=labelled_path("PATH.json"), action="append", required=True, metavar="LABEL=PATH",
                   help="an eval_3dmatch --json file and its legend label (repeat; same label = same colour)")
    p.add_argument("--png", type=Path, help="write the figure here")
    p.add_argument("--title", default="", help="figure title (default: none)")
    p.add_argument("--metric", default="RR", choices=("RR", "RR_pairs"),
                   help="RR: mean over scenes (the benchmark's; default); RR_pairs: over all pairs (what "
                        "train_3dmatch prints)")
    p.add_argument("--json", type=Path, help="write the table as JSON here")
    add_verbose_arg(p)
    return p


def load_rows(runs: list[tuple[str, Path]], metric: str = "RR") -> list[dict]:
    """One row per run: label, benchmark, pairs, seeds, samples, RR (``metric``: "RR" or "RR_pairs", mean over
    seeds) and per-seed RR."""
    rows = []
    for label, path in runs:
        require_file(path, "--run")
        try:
            data = json.loads(path.read_text())
            results = data["results"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise InputError(f"--run {path}: not an eval_3dmatch --json file ({e})") from None
        samples = sorted((int(n) for n in results if n != "all"), reverse=True)
        whole = results["all"][metric] if "all" in results else None  # an estimator without sampling (LGR)
        rows.append({"label": label, "path": str(path), "benchmark": data.get("benchmark", "?"),
                     "pairs": data.get("pairs"), "seeds": data.get("seeds"), "samples": samples,
                     "metric": metric, "RR_all": whole, "RR": [results[str(n)][metric] for n in samples],
                     "RR_per_seed": [[s[metric] for s in results[str(n)].get("per_seed", [])] for n in samples]})
    return rows


def table(rows: list[dict]) -> str:
    counts = sorted({n for r in rows for n in r["samples"]}, reverse=True)
    every = any(r["RR_all"] is not None for r in rows)
    lines = [f"{'benchmark':<11}{'method':<22}{'pairs':>6}" + "".join(f"{n:>12}" for n in counts)
             + (f"{'all points':>12}" if every else "")]
    for r in rows:
        cells = []
        for n in counts:
            if n not in r["samples"]:
                cells.append(f"{'-':>12}")
                continue
            i = r["samples"].index(n)
            per = r["RR_per_seed"][i]
            spread = f"+-{50 * (max(per) - min(per)):.1f}" if len(per) > 1 else ""
            cells.append(f"{100 * r['RR'][i]:>7.1f}{spread:>5}")
        if every:
            cells.append(f"{100 * r['RR_all']:>12.1f}" if r["RR_all"] is not None else f"{'-':>12}")
        lines.append(f"{r['benchmark']:<11}{r['label']:<22}{r['pairs']!s:>6}" + "".join(cells))
    return "\n".join(lines)


def plot(rows: list[dict], png: Path, title: str = "") -> Path:
    matplotlib.use("Agg")
    benches = list(dict.fromkeys(r["benchmark"] for r in rows))
    labels = list(dict.fromkeys(r["label"] for r in rows))
    colours = {lab: f"C{i}" for i, lab in enumerate(labels)}
    fig, axes = plt.subplots(1, len(benches), figsize=(4.8 * len(benches), 3.8), squeeze=False)
    for ax, bench in zip(axes[0], benches, strict=True):
        ticks = set()
        for r in (r for r in rows if r["benchmark"] == bench):
            label = f"{r['label']} ({r['pairs']} pairs, {len(r['seeds'] or [0])} seeds)"
            if r["samples"]:
                ax.plot(r["samples"], [100 * v for v in r["RR"]], "o-", color=colours[r["label"]], label=label)
                ticks.update(r["samples"])
            if r["RR_all"] is not None:  # no sampling: one value, drawn across the axis
                ax.axhline(100 * r["RR_all"], color=colours[r["label"]], ls="--", label=label + ", all points")
        ax.set_xscale("log")
        if ticks:
            ax.set_xticks(sorted(ticks), [str(n) for n in sorted(ticks)])
        ax.minorticks_off()
        ax.set_xlabel("sampled points per cloud")
        ax.set_ylabel("registration recall (%)" + (", over pairs" if r["metric"] == "RR_pairs" else ""))
        ax.set_ylim(0, 100)
        ax.set_title(bench)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


@command
def main(argv: list[str] | None = None) -> list[dict]:
    args = build_parser().parse_args(argv)
    check_output_file(args.png, "--png")
    check_output_file(args.json, "--json")
    rows = load_rows(args.run, args.metric)
    print(table(rows))
    if args.png:
        print(f"wrote {plot(rows, args.png, args.title)}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
