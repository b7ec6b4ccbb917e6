"""Compare our network with the PyTorch reference (GeoTransformer) number for number on a reference folder.

    python -m experiments.compare_reference --reference ../shared/reference/geotransformer_3dmatch_small
    python -m experiments.compare_reference --reference DIR --json compare.json --tolerance 1e-4

A reference folder holds ``snapshot.pth.tar`` (the reference model's torch checkpoint), ``inputs.npz`` (its stacked
pyramid and the two input clouds), ``taps.npz`` (its activations) and ``meta.json`` (its configuration); see
``../shared/reference/README.md``. The snapshot is imported (``gmonet_jax.reference.import_state_dict``: the widths
are read off the tensors, the rest of the configuration from ``meta.json``), then our network runs

(a) on the reference's own pyramid: every tap is compared - backbone blocks, decoder, geometric-embedding rows,
    transformer outputs, coarse and fine features - as max |ours - ref| and relative error max |ours - ref| /
    max |ref|; the coarse matching (top-k of the dual-normalised scores) is compared as a set;
(b) through our own data pipeline from the two input clouds: the pyramid is compared (points as sets, neighbour /
    subsampling / upsampling rows as sets; rows that differ only in points tied at the cut-off distance are
    counted as ties), the GT superpoint-patch overlaps are compared (pairs that differ must involve a float32 tie
    of the reference's arithmetic), and the taps are reported (rows next to a tied neighbourhood differ).

The reference's test-time estimator runs on device (``eval.lgr_grouping = "reference"``: coarse matching, learnable
OT with dustbin, mutual top-k, LGR) from our network's outputs on (a) - checked: correspondences and estimated
transform against the reference's - and on (b) (reported).

Exit status 0 when every tap of (a) is within --tolerance and the checks of (a) and (b) pass, 1 otherwise, 2 for a
bad folder. The JSON has ``taps`` ({name: {max_abs, rel}}), ``max_rel``, ``pipeline``, ``gt_node_corr``,
``coarse_matching``, ``fine_matching``, ``registration`` and ``checks``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.common import add_verbose_arg, check_output_file, command, lazy, positive_float

reference = lazy("gmonet_jax.reference")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.compare_reference", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", type=Path, required=True,
                   help="reference folder (snapshot.pth.tar, inputs.npz, taps.npz, meta.json)")
    p.add_argument("--json", type=Path, help="write the full comparison as JSON here")
    p.add_argument("--tolerance", type=positive_float, default=1e-4,
                   help="largest relative error allowed per tap (default 1e-4; float32 gives ~1e-6)")
    p.add_argument("--no-pipeline", action="store_true", help="skip (b), the comparison through our own pipeline")
    add_verbose_arg(p)
    return p


def _registration_line(r: dict, where: str, checked: bool = True) -> str:
    verdict = ("ok" if r["ok"] else "MISMATCH") if checked else "informative, not checked"
    return (f"registration on device (eval.lgr_grouping 'reference') {where}: {r['correspondences']} of "
            f"{r['reference_correspondences']} correspondences (Jaccard {r['jaccard']:.3f}), estimated transform "
            f"{r['estimated_transform']['rel']:.1e} relative ({verdict})")


def table(result: dict) -> str:
    """One row per tap: max abs error, relative error, and whether it is within the tolerance."""
    tol = result["tolerance"]
    lines = [f"{'tap':<28} {'max |ours - ref|':>17} {'relative':>10}  ok"]
    for name, v in result["taps"].items():
        lines.append(f"{name:<28} {v['max_abs']:>17.3e} {v['rel']:>10.2e}  {'yes' if v['rel'] <= tol else 'NO'}")
    if "coarse_matching" in result:
        cm = result["coarse_matching"]
        lines.append(f"coarse matching: {cm['common']} of {cm['k']} correspondences common "
                     f"({'ok' if cm['ok'] else 'MISMATCH'})")
    if "fine_matching" in result:
        f = result["fine_matching"]
        lines.append(f"fine matching (learnable OT with dustbin, top-k, LGR) on the reference's patches: log "
                     f"assignment {f['log_assignment']['rel']:.1e} relative, {f['correspondences']} of "
                     f"{f['reference_correspondences']} correspondences (Jaccard {f['jaccard']:.3f}), estimated "
                     f"transform {f['estimated_transform']['rel']:.1e} relative ({'ok' if f['ok'] else 'MISMATCH'})")
    if "pipeline" in result:
        pyr = result["pipeline"]
        for lv in pyr["levels"]:
            rows = ", ".join(f"{k} {v['equal']} equal / {v['tied']} tied / {v['other']} other"
                             for k, v in lv.items() if isinstance(v, dict))
            lines.append(f"pipeline level {lv['level']}: points {lv['points']} (max error "
                         f"{lv['max_point_error']:.1e} m, {lv['max_point_error_rel']:.1e} relative); {rows}")
        lines.append(f"pipeline taps: max relative error {pyr['max_rel']:.2e} (rows near tied neighbourhoods "
                     "differ; informative, not checked)")
        if "registration" in pyr:
            lines.append(_registration_line(pyr["registration"], "through our pipeline", checked=False))
    if "registration" in result:
        lines.append(_registration_line(result["registration"], "on the reference's pyramid, our patches"))
    if "gt_node_corr" in result:
        g = result["gt_node_corr"]
        ra = g["reference_arithmetic"]
        lines.append(f"GT patch overlaps, the reference's float32 arithmetic on its pyramid: {ra['common']} of "
                     f"{g['reference']} pairs common, {ra['pairs']} found, max overlap error "
                     f"{ra['max_overlap_error']:.1e} ({'ok' if ra['ok'] else 'MISMATCH'})")
        lines.append(f"GT patch overlaps, our labels (exact distances): {g['common']} of {g['reference']} pairs "
                     f"common, ours {g['ours']}, {g['differing']} differ ({g['differing_at_ties']} at float32 ties "
                     f"of the reference's arithmetic) ({'ok' if g['ok'] else 'MISMATCH'})")
    checks = ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in result["checks"].items())
    lines.append(f"max relative error {result['max_rel']:.2e} (tolerance {tol:g}); checks: {checks}")
    return "\n".join(lines)


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_output_file(args.json, "--json")
    if not args.reference.is_dir():
        raise SystemExit(f"--reference {args.reference}: not a folder")
    result = reference.compare_folder(args.reference, tolerance=args.tolerance, pipeline=not args.no_pipeline)
    print(f"reference {args.reference}: {result['config']['stages']} stages, init_dim {result['config']['init_dim']}, "
          f"hidden {result['config']['hidden_dim']}; {result['import']['mapped']} tensors imported, "
          f"{len(result['import']['unused'])} unused")
    print(table(result))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1, default=float))
        print(f"wrote {args.json}")
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
