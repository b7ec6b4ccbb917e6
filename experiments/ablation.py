"""The paper's Table II at CPU scale: does graph-matching supervision help?

    python -m experiments.ablation --preset indoor_cpu --variants baseline,pgm,mbm,full --seeds 0,1 \\
        --workdir ~/runs/ablation --max-steps 3000
    python -m experiments.ablation ... --resume          # after an interruption: finished runs are kept

Every variant trains with the same preset, data, schedule, steps and seeds - only the loss switches differ:

    baseline  circle + overlap + fine circle   (loss.use_pgm = false, use_mbm = false, use_fine_circle = true)
    pgm       + L_cpgm on superpoints (PGMO)   (use_pgm = true,  use_mbm = false, use_fine_circle = true)
    mbm       L_mbm (FGMO) for the fine circle (use_pgm = false, use_mbm = true,  use_fine_circle = false)
    full      both: the paper's total          (use_pgm = true,  use_mbm = true,  use_fine_circle = false)

The paper's baseline names the coarse circle and fine overlap losses only, but something must train the fine
features it matches: here the fine circle loss L_c the paper drafted (commented out beside L_mbm), which L_mbm
replaces (docs/interpretation.md, "Ablation baseline"). The preset's schedule of each term (``loss.pgm_*``,
``loss.mbm_*``) applies wherever that term is on. Each
run is ``train_3dmatch`` in its own process (``<workdir>/<variant>-s<seed>``, continued with ``--resume`` when
it was cut off), then evaluated on the same pairs with the same protocol: the synthetic test split's two bands
(the first ``--eval-pairs`` of each) and, when present, the real pairs of ``../shared/data/3dmatch`` (both bands),
at each ``--samples`` count with RANSAC and once with LGR. Written into ``--workdir``: ``ablation.json`` (per
variant and seed: RR per set, estimator and sample count, the fine IR and FMR, steps, wall seconds; the pairs
entering RR per set), ``ablation.md`` (the table beside
the paper's Table II, differences to the baseline in points and whether each exceeds the seed range) and
``ablation.png`` (RR per variant with its range over seeds; validation coarse precision per variant; the final fine
inlier ratio per variant).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from experiments.common import add_verbose_arg, comma_list, command, lazy, nonneg_int, positive_int, write_output
from gmonet_jax.paths import shared_data_dir

checkpoints, inference = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.inference")
sources, synthetic = lazy("gmonet_jax.data.sources"), lazy("gmonet_jax.data.synthetic")
registration, evaluation = lazy("gmonet_jax.registration"), lazy("gmonet_jax.registration.evaluate")
np = lazy("numpy")
matplotlib, plt = lazy("matplotlib"), lazy("matplotlib.pyplot")


#: variant -> (loss.use_pgm, loss.use_mbm); the fine circle loss is on exactly where L_mbm is off
VARIANTS = {"baseline": (False, False), "pgm": (True, False), "mbm": (False, True), "full": (True, True)}
#: the paper's Table II (3DMatch / 3DLoMatch RR %, 5000 samples): the baseline and each variant's gain (pp)
PAPER_GAINS = {"pgm": (0.58, 0.6), "mbm": (1.38, 3.0), "full": (2.08, 5.0)}
ESTIMATORS = ("ransac", "lgr")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.ablation", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="indoor_cpu", help="training preset shared by every variant (default "
                   "indoor_cpu; 'test' for a smoke run)")
    p.add_argument("--variants", type=comma_list(str, "variant names"), default=tuple(VARIANTS),
                   help=f"comma list of {', '.join(VARIANTS)} (default all)")
    p.add_argument("--seeds", type=comma_list(int, "seeds"), default=(0, 1), help="training seeds (default 0,1)")
    p.add_argument("--workdir", type=Path, required=True, help="folder of the runs and the results")
    p.add_argument("--resume", action="store_true", help="continue: keep finished runs and evaluations, resume "
                   "cut-off runs from their last checkpoint (without it an existing --workdir is refused)")
    p.add_argument("--max-steps", type=positive_int, default=None, help="train each run this many steps (the "
                   "same for all; default: the preset's whole schedule)")
    p.add_argument("--synthetic-root", type=Path, default=None, help="the synthetic dataset (default: the "
                   "preset's world in the cache)")
    p.add_argument("--eval-pairs", type=nonneg_int, default=100, help="synthetic test pairs per band (0: all; "
                   "default 100)")
    p.add_argument("--samples", type=comma_list(int, "sample counts"), default=(5000, 1000, 250),
                   help="RANSAC sample counts (default 5000,1000,250)")
    p.add_argument("--estimators", type=comma_list(str, "estimators"), default=ESTIMATORS,
                   help="ransac and/or lgr (default both)")
    p.add_argument("--real-pairs", type=Path, default=None, help="folder of real npz pairs (default "
                   "../shared/data/3dmatch when present; 'none' to skip)")
    p.add_argument("--train-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for every train_3dmatch run, e.g. --train-arg=--set "
                        "--train-arg=train.val_pairs=8 (repeatable)")
    add_verbose_arg(p)
    return p


def check_args(args) -> None:
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; choose from {', '.join(VARIANTS)}")
    bad = [e for e in args.estimators if e not in ESTIMATORS]
    if bad:
        raise SystemExit(f"--estimators: unknown {bad}; choose from ransac, lgr")
    if any(n <= 0 for n in args.samples):
        raise SystemExit(f"--samples: counts must be positive, got {list(args.samples)}")
    if args.workdir.exists() and any(args.workdir.iterdir()) and not args.resume:
        raise SystemExit(f"--workdir {args.workdir} holds an earlier ablation: pass --resume to continue it, or "
                         "choose another folder")


def run_name(variant: str, seed: int) -> str:
    return f"{variant}-s{seed}"


def _state(workdir: Path) -> dict:
    path = workdir / "ablation_state.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _save_state(workdir: Path, state: dict) -> None:
    write_output(workdir / "ablation_state.json", json.dumps(state, indent=1), "ablation state")


def variant_switches(variant: str) -> dict[str, bool]:
    """The loss switches of one variant (``LossConfig`` fields): L_cpgm, L_mbm, and the fine circle loss exactly
    where L_mbm is off."""
    use_pgm, use_mbm = VARIANTS[variant]
    return {"use_pgm": use_pgm, "use_mbm": use_mbm, "use_fine_circle": not use_mbm}


def train_command(args, variant: str, seed: int, resume: bool) -> list[str]:
    switches = [a for k, on in variant_switches(variant).items() for a in ("--set", f"loss.{k}={str(on).lower()}")]
    cmd = [sys.executable, "-m", "experiments.train_3dmatch", "--preset", args.preset,
           "--workdir", str(args.workdir / run_name(variant, seed)), "--no-eval", "--no-progress", *switches,
           "--set", f"train.seed={seed}", "--resume" if resume else "--overwrite"]
    if args.max_steps is not None:
        cmd += ["--max-steps", str(args.max_steps)]
    if args.synthetic_root is not None:
        cmd += ["--synthetic-root", str(args.synthetic_root)]
    return cmd + list(args.train_arg)


def train_run(args, variant: str, seed: int, state: dict, log=print) -> None:
    """Train one run to its end (``summary.json`` written), resuming a cut-off one; wall seconds accumulate in
    the state across invocations."""
    name = run_name(variant, seed)
    folder = args.workdir / name
    entry = state.setdefault(name, {"wall_s": 0.0})
    if (folder / "summary.json").is_file() and entry.get("trained"):
        return
    resume = (folder / "checkpoints").is_dir()
    log(f"[ablation] training {name}" + (" (resuming)" if resume else ""))
    t0 = time.time()
    proc = subprocess.run(train_command(args, variant, seed, resume), cwd=Path(__file__).resolve().parents[1],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    entry["wall_s"] += time.time() - t0
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "train.log", "a") as f:
        f.write(proc.stdout)
    if proc.returncode != 0:
        _save_state(args.workdir, state)
        tail = "\n".join(proc.stdout.strip().splitlines()[-5:])
        raise SystemExit(f"[ablation] training {name} failed (exit {proc.returncode}); its log: "
                         f"{folder / 'train.log'}\n{tail}")
    summary = json.loads((folder / "summary.json").read_text())
    entry.update(trained=True, steps=int(summary["steps"]))
    _save_state(args.workdir, state)


def eval_sets(args, world: str) -> list[tuple[str, str, object, object]]:
    """(set name, benchmark, pair source, gt.info lookup) of every evaluation set; ``world``: the runs'
    ``data.synthetic_world`` (the synthetic test split's, unless ``--synthetic-root``)."""
    root = args.synthetic_root or synthetic.default_cache_dir(0, synthetic.WORLDS[world])
    sets = []
    for bench in ("3DMatch", "3DLoMatch"):
        src = sources.ThreeDMatchSource(root, "test", benchmark=bench)
        n = len(src) if args.eval_pairs == 0 else min(args.eval_pairs, len(src))
        sets.append((f"synthetic {bench}", bench, sources.SubsetSource(src, range(n)),
                     registration.GtInfoLookup(Path(root) / "metadata" / "benchmarks")))
    real = args.real_pairs
    if real is None:
        shared = shared_data_dir()
        real = shared / "3dmatch" if shared is not None and (shared / "3dmatch").is_dir() else None
    elif str(real) == "none":
        real = None
    if real is not None:
        for bench in ("3DMatch", "3DLoMatch"):
            src = sources.NpzPairSource(real, benchmark=bench)
            if len(src):
                sets.append((f"real {bench}", bench, src,
                             registration.GtInfoLookup(Path(real) / "metadata" / "benchmarks")))
    return sets


def evaluate_run(args, variant: str, seed: int, log=print) -> dict:
    """RR (pair-weighted) of one trained run on every set, ``{set: {estimator: {samples: RR}}}``, with the fine
    correspondences' inlier ratio and feature-matching recall at each RANSAC sample count (``ir``, ``fmr``);
    cached in the run's folder (``ablation_eval.json``; one from before ``ir`` was recorded is evaluated again)."""
    folder = args.workdir / run_name(variant, seed)
    out = folder / "ablation_eval.json"
    if out.is_file():
        cached = json.loads(out.read_text())
        if all("ir" in row for row in cached.values()):
            return cached
        log(f"[ablation] {run_name(variant, seed)}: its evaluation has no inlier ratios; evaluating again")
    # the schedule's end, not "best"
    params, cfg, _ = checkpoints.load_checkpoint_params(folder / "checkpoints" / "latest")
    describer = inference.NetworkDescriber(params, cfg)
    result: dict = {}
    for name, bench, source, lookup in eval_sets(args, cfg.data.synthetic_world):
        row = result.setdefault(name, {"pairs": len(source)})
        for est in args.estimators:
            samples = tuple(args.samples) if est == "ransac" else (min(args.samples),)
            rep = evaluation.evaluate(source, describer, cfg.eval.replace(samples=samples), benchmark=bench,
                                      gt_info=lookup, on_missing_info="rmse", features_name="gmonet", progress=False,
                                      estimator=est)
            counts = samples if est == "ransac" else (evaluation.ALL_POINTS,)
            row[est] = {str(n): float(rep.summary(n)["RR_pairs"]) for n in counts}
            if est == "ransac" or "ir" not in row:  # the correspondences' quality, whatever estimates from them
                for key, metric in (("ir", "IR"), ("fmr", "FMR")):
                    row[key] = {str(n): float(rep.summary(n)[metric]) for n in counts}
        log(f"[ablation] {run_name(variant, seed)} {name}: " + ", ".join(
            f"{e} {k} {100 * v:.1f}%" for e in args.estimators for k, v in row[e].items())
            + ", IR " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in row["ir"].items()))
    write_output(out, json.dumps(result, indent=1), "evaluation", results=True)
    return result


def training_seconds(metrics: Path) -> float:
    """Wall seconds of a run's training loop from its ``metrics.jsonl``: each row's ``time`` counts from its
    process's start, so a resumed run's rows start again near 0 and the chunks' last times add up (the steps cut
    back at a resume are not counted: what the kept steps took)."""
    total, last = 0.0, 0.0
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            t = json.loads(line).get("time") if line.strip() else None
            if t is None:
                continue
            if t < last:  # a new chunk
                total += last
            last = t
    return total + last


def collect(args, state: dict) -> dict:
    """ablation.json's content, from the per-run evaluation files; a run's wall seconds are its training loop's
    over every chunk (the driver's own clock misses a chunk cut off with the session)."""
    runs = {}
    for v in args.variants:
        for s in args.seeds:
            name = run_name(v, s)
            folder = args.workdir / name
            entry = state.get(name, {})
            runs.setdefault(v, {})[str(s)] = {
                "steps": entry.get("steps"),
                "wall_s": round(training_seconds(folder / "metrics.jsonl") or entry.get("wall_s", 0.0), 1),
                "rr": json.loads((folder / "ablation_eval.json").read_text())}
    first = args.workdir / run_name(args.variants[0], args.seeds[0]) / "config.json"
    world = json.loads(first.read_text())["data"]["synthetic_world"]
    # the pairs that enter RR, per set (the same for every run): one of them is 100 / counted points of RR
    # (the loaded sample's meta: an npz pair's describe() has no benchmark until its file is read)
    counted = {name: sum(evaluation.counted_pair(source[i].meta) for i in range(len(source)))
               for name, _, source, _ in eval_sets(args, world)}
    return {"preset": args.preset, "max_steps": args.max_steps, "seeds": list(args.seeds),
            "samples": list(args.samples), "estimators": list(args.estimators), "counted_pairs": counted,
            "runs": runs}


def _cells(result: dict) -> list[tuple[str, str, str]]:
    """(set, estimator, samples) columns present in every run."""
    first = next(iter(next(iter(result["runs"].values())).values()))["rr"]
    return [(st, est, n) for st, row in first.items() for est in result["estimators"] if est in row
            for n in row[est]]


def _values(result: dict, variant: str, cell) -> list[float]:
    st, est, n = cell
    return [100 * run["rr"][st][est][n] for run in result["runs"][variant].values()]


def table(result: dict) -> str:
    """Markdown: mean RR (range over seeds) per variant and column; differences to the baseline in points, marked
    * when larger than the seed ranges of both and than one pair of the set (the seed range is the spread used: a
    paired bootstrap over test pairs would need more pairs than the sets have)."""
    cells = _cells(result)
    head = "| variant | " + " | ".join(f"{st} {est} {n}" for st, est, n in cells) + " |"
    lines = [head, "|" + "---|" * (len(cells) + 1)]
    base = result["runs"].get("baseline")
    for v in result["runs"]:
        row = []
        for c in cells:
            vals = _values(result, v, c)
            mean, lo, hi = sum(vals) / len(vals), min(vals), max(vals)
            text = f"{mean:.1f} ({lo:.1f}-{hi:.1f})"
            if base is not None and v != "baseline":
                bvals = _values(result, "baseline", c)
                diff = mean - sum(bvals) / len(bvals)
                one_pair = 100.0 / max(result.get("counted_pairs", {}).get(c[0], 0), 1)
                big = abs(diff) > max(hi - lo, max(bvals) - min(bvals), one_pair)
                text += f" {diff:+.1f}{'*' if big else ''}"
            row.append(text)
        lines.append(f"| {v} | " + " | ".join(row) + " |")
    paper = ["", "The paper's Table II (3DMatch / 3DLoMatch RR gain over its baseline, 5000 samples, pp): "
             + "; ".join(f"{v} +{a} / +{b}" for v, (a, b) in PAPER_GAINS.items()) + ".",
             "RR: pair-weighted registration recall (%), mean over seeds (range); differences to the baseline in "
             "points, * where larger than both seed ranges and than one pair (pairs entering RR: "
             + ", ".join(f"{k} {n}" for k, n in result.get("counted_pairs", {}).items()) + ")."]
    return "\n".join(lines + paper + quality_table(result)) + "\n"


def _quality(result: dict, variant: str, st: str, key: str) -> list[float] | None:
    """One variant's ``ir`` or ``fmr`` (%) on one set at the most RANSAC samples, per seed (None if unrecorded)."""
    rows = [run["rr"][st] for run in result["runs"][variant].values()]
    if not all(key in r for r in rows):
        return None
    return [100 * r[key][max(r[key], key=int)] for r in rows]


def quality_table(result: dict) -> list[str]:
    """Markdown lines: the fine correspondences' inlier ratio and feature-matching recall per variant and set (at
    the most RANSAC samples), mean (range over seeds) - what the fine losses train, before any estimator."""
    sets = list(next(iter(next(iter(result["runs"].values())).values()))["rr"])
    cols = [(st, key) for st in sets for key in ("ir", "fmr")]
    rows = []
    for v in result["runs"]:
        vals = [_quality(result, v, st, key) for st, key in cols]
        if any(x is None for x in vals):
            return []
        rows.append(f"| {v} | " + " | ".join(f"{np.mean(x):.1f} ({min(x):.1f}-{max(x):.1f})" for x in vals) + " |")
    head = "| variant | " + " | ".join(f"{st} {key.upper()}" for st, key in cols) + " |"
    return ["", head, "|" + "---|" * (len(cols) + 1), *rows,
            "", f"IR: inlier ratio of the fine correspondences (%, {max(result['samples'])} sampled points), FMR: "
            "feature-matching recall (pairs with IR > 5 %); mean over seeds (range)."]


def plot(result: dict, workdir: Path, png: Path) -> None:
    """RR per variant (bars: range over seeds), the validation coarse precision over training and the final fine
    inlier ratio per variant (the training loop's validation does not measure the fine level, and only the last
    checkpoints are kept, so the fine level is read at the end)."""
    matplotlib.use("Agg")
    cells = [c for c in _cells(result) if c[1] == "ransac"][:4] or _cells(result)[:4]
    sets = list(next(iter(next(iter(result["runs"].values())).values()))["rr"])
    fig, (ax, ax2, ax3) = plt.subplots(1, 3, figsize=(19, 4.5), gridspec_kw={"width_ratios": [2.2, 1.2, 1.2]})
    variants = list(result["runs"])
    width = 0.8 / max(len(variants), 1)

    def bars(axis, k, vals, label):
        mean = np.array([np.mean(x) for x in vals])
        err = np.array([[m - min(x) for m, x in zip(mean, vals, strict=True)],
                        [max(x) - m for m, x in zip(mean, vals, strict=True)]])
        axis.bar(np.arange(len(vals)) + k * width, mean, width, yerr=err, capsize=3, label=label)

    for k, v in enumerate(variants):
        bars(ax, k, [_values(result, v, c) for c in cells], v)
        ir = [_quality(result, v, st, "ir") for st in sets]
        if all(x is not None for x in ir):
            bars(ax3, k, ir, v)
        curves = []
        for s in result["runs"][v]:
            rows = [json.loads(r) for r in (workdir / run_name(v, int(s)) / "metrics.jsonl").read_text().splitlines()
                    if r.strip()]
            curves.append([(r["step"], r["coarse_precision"]) for r in rows if r["kind"] == "val"])
        if curves and curves[0]:
            steps = [st for st, _ in curves[0]]
            ax2.plot(steps, np.mean([[cp for _, cp in c[:len(steps)]] for c in curves], 0), "o-", label=v)
    ax.set_xticks(np.arange(len(cells)) + 0.4 - width / 2, [f"{st}\n{est} {n}" for st, est, n in cells], fontsize=8)
    ax.set_ylabel("registration recall (%)")
    ax.set_title("RR per variant (bars: range over seeds)")
    ax.legend(fontsize=8)
    ax2.set_title("validation coarse precision (mean over seeds)" if ax2.lines else "no validation rows")
    ax2.set_xlabel("step")
    if ax2.lines:
        ax2.legend(fontsize=8)
    ax3.set_xticks(np.arange(len(sets)) + 0.4 - width / 2, [st.replace(" ", "\n") for st in sets], fontsize=8)
    ax3.set_ylabel("inlier ratio (%)")
    ax3.set_title(f"fine inlier ratio at the end ({max(result['samples'])} points)" if ax3.patches
                  else "no inlier ratios recorded")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


@command
def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    check_args(args)
    args.workdir.mkdir(parents=True, exist_ok=True)
    state = _state(args.workdir)
    for v in args.variants:
        for s in args.seeds:
            train_run(args, v, s, state)
            evaluate_run(args, v, s)
    result = collect(args, state)
    write_output(args.workdir / "ablation.json", json.dumps(result, indent=1), "ablation.json", results=True)
    text = table(result)
    write_output(args.workdir / "ablation.md", text, "ablation.md")
    plot(result, args.workdir, args.workdir / "ablation.png")
    print(text)
    print(f"wrote {args.workdir / 'ablation.json'}, ablation.md, ablation.png")
    return result


if __name__ == "__main__":
    main()
