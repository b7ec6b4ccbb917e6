"""How the acceptance test's thresholds trade missed registrations for wrong ones (registration.acceptance).

Registers the synthetic *validation* pairs (never the test sets: the thresholds are chosen here) with each named
method, then, for a grid of ``min_inlier_ratio`` values (``min_inliers`` and ``min_fitness`` at the config's),
reports among the counted pairs: the share reported as registered (found), the share of correct registrations
refused (missed) and the share of reported registrations that are wrong (false). The chosen defaults and this
table: docs/interpretation.md, "Acceptance".

    python -m experiments.acceptance_study --methods fpfh --pairs 60
    python -m experiments.acceptance_study --checkpoint model.npz --methods fpfh,ransac,lgr --json a.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

from experiments.common import add_verbose_arg, check_output_file, comma_list, command, lazy, positive_int, write_json
from gmonet_jax.config import get_config

inference = lazy("gmonet_jax.inference")
sources, synthetic = lazy("gmonet_jax.data.sources"), lazy("gmonet_jax.data.synthetic")
registration = lazy("gmonet_jax.registration")


RATIOS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.08, 0.1)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.acceptance_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, help="network (orbax workdir or .npz) for the methods ransac and lgr")
    p.add_argument("--methods", type=comma_list(str, "method names"), default=("fpfh",),
                   help="comma list of fpfh (FPFH + RANSAC), ransac (network + RANSAC), lgr (network + LGR)")
    p.add_argument("--synthetic-root", type=Path, default=None, help="synthetic dataset (default: the cache's)")
    p.add_argument("--pairs", type=positive_int, default=60, help="validation pairs, spread over the split")
    p.add_argument("--samples", type=positive_int, default=5000, help="interest points per cloud (RANSAC)")
    p.add_argument("--json", type=Path, help="write the per-pair numbers and the table")
    add_verbose_arg(p)
    return p


def tradeoff(rows: list[dict], ratio: float) -> dict[str, float]:
    """Found / missed / false shares among ``rows`` (dicts with success, found, failure, agree_ratio) when the
    inlier-ratio threshold is ``ratio`` and every other criterion stays as judged."""
    other = [r["found"] or ("min_inlier_ratio" in (r["failure"] or "")) for r in rows]  # passed the rest
    found = [o and r["agree_ratio"] >= ratio for o, r in zip(other, rows, strict=True)]
    good = [r["success"] for r in rows]
    n_found, n_good = sum(found), sum(good)
    return {"min_inlier_ratio": ratio, "found": n_found / max(len(rows), 1),
            "missed": sum(g and not f for g, f in zip(good, found, strict=True)) / max(n_good, 1),
            "false": sum(f and not g for g, f in zip(good, found, strict=True)) / max(n_found, 1)}


@command
def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    check_output_file(args.json, "--json")
    bad = [m for m in args.methods if m not in ("fpfh", "ransac", "lgr")]
    if bad:
        raise SystemExit(f"--methods: unknown {bad}; choose from fpfh, ransac, lgr")
    if any(m != "fpfh" for m in args.methods) and args.checkpoint is None:
        raise SystemExit("--methods ransac / lgr need --checkpoint")

    root = synthetic.ensure_default_dataset(args.synthetic_root)
    source = sources.ThreeDMatchSource(root, "val")
    step = max(len(source) // args.pairs, 1)
    pairs = [source[i] for i in range(0, len(source), step)][: args.pairs]
    out: dict = {"pairs": len(pairs), "methods": {}}
    for method in args.methods:
        if method == "fpfh":
            cfg = get_config("3dmatch")
            describe_fn = registration.FPFHDescriber(cfg.data.voxel_size)
        else:
            describe_fn = inference.from_checkpoint(args.checkpoint)
            cfg = describe_fn.cfg
        ev = cfg.eval.replace(samples=(args.samples,))
        report = registration.evaluate(pairs, describe_fn, ev, benchmark="val", criterion="3dmatch",
                                       on_missing_info="rmse", features_name=method,
                                       estimator="lgr" if method == "lgr" else "ransac")
        rows = [{"success": bool(r.success), "found": bool(r.found), "failure": r.failure,
                 "agree_ratio": float(r.agree_ratio), "agreeing": int(r.agreeing), "fitness": float(r.fitness),
                 "spread": float(r.agree_spread)}
                for rs in report.records.values() for r in rs if r.counted]
        table = [tradeoff(rows, ratio) for ratio in RATIOS]
        out["methods"][method] = {"rows": rows, "table": table, "RR": sum(r["success"] for r in rows) / len(rows)}
        print(f"{method}: {len(rows)} counted pairs, RR {100 * out['methods'][method]['RR']:.1f}%")
        print(f"{'min_inlier_ratio':>18}{'found %':>10}{'missed %':>10}{'false %':>10}")
        for t in table:
            print(f"{t['min_inlier_ratio']:>18g}{100 * t['found']:>10.1f}{100 * t['missed']:>10.1f}"
                  f"{100 * t['false']:>10.1f}")
    if args.json is not None:
        write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
