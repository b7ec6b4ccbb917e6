"""The trained model beside the FPFH + RANSAC baseline on the same test pairs - what the training commands report
after a run on the synthetic datasets - and the KITTI protocol's view of a report.

* :func:`versus_fpfh_3dmatch`: registration recall of the model and of FPFH on a 3DMatch-layout test split (both
  benchmarks, gt.info criterion with the RMSE fallback), at one sample count.
* :func:`versus_fpfh_kitti`: the same under the KITTI criterion; the model reads the pairs at its input voxel,
  FPFH at the KITTI protocol's 0.3 m voxel and RANSAC settings.
* :func:`kitti_results`: an :class:`~gmonet_jax.registration.evaluate.EvalReport`'s JSON with RTE in cm.

On several processes the pairs are split over them and the results gathered (:func:`evaluate`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from gmonet_jax.common import quiet
from gmonet_jax.config import Config, get_config
from gmonet_jax.data.sources import ThreeDMatchSource
from gmonet_jax.inference import NetworkDescriber
from gmonet_jax.registration.evaluate import evaluate
from gmonet_jax.registration.fpfh import FPFHDescriber
from gmonet_jax.registration.metrics import GtInfoLookup

__all__ = ["versus_fpfh_3dmatch", "versus_fpfh_kitti", "kitti_results"]

_KEYS_3DMATCH = ("RR", "RR_pairs", "RRE", "RTE", "IR", "FMR")
_KEYS_KITTI = ("RR", "RR_pairs", "RRE", "RTE", "RTE_cm", "IR", "FMR")


def versus_fpfh_3dmatch(params, cfg: Config, root: str | Path, max_pairs: int | None = None, *,
                        progress: bool = False, ladder=None, log: Callable = quiet,
                        others: Mapping[str, tuple[Any, Config]] | None = None) -> dict[str, Any]:
    """``{benchmark: {"pairs", "samples", "gmonet": {RR, ...}, "fpfh": {...}}}`` on the test split of the
    3DMatch-layout dataset at ``root`` (the first ``max_pairs`` pairs of each benchmark; None: all), at 1000
    sample points (the preset's largest count when 1000 is not one of them).

    ``others``: more models (``name -> (params, their config)``, e.g. a shipped model) evaluated on the same pairs
    under the same protocol (``cfg.eval``), each under its name beside "gmonet"; one line per benchmark compares
    them all."""

    root = Path(root)
    results = {}
    samples_n = 1000 if 1000 in cfg.eval.samples else max(cfg.eval.samples)
    lookup = GtInfoLookup(root / "metadata" / "benchmarks")
    ecfg = cfg.eval.replace(samples=(samples_n,))
    methods = [("gmonet", "this run", lambda: NetworkDescriber(params, cfg, ladder=ladder), ecfg)]
    for name, (p, c) in (others or {}).items():
        if name in ("gmonet", "fpfh"):
            raise ValueError(f"versus_fpfh_3dmatch: another model may not be named {name!r}")
        methods.append((name, f"shipped {name!r}", lambda p=p, c=c: NetworkDescriber(p, c, ladder=ladder), ecfg))
    methods.append(("fpfh", "FPFH+RANSAC", FPFHDescriber, ecfg.replace(ransac_distance=0.05)))
    for bench in ("3DMatch", "3DLoMatch"):
        source = ThreeDMatchSource(root, "test", benchmark=bench)
        n = len(source) if max_pairs is None else min(max_pairs, len(source))
        pairs = [source[i] for i in range(n)]
        row = {}
        for name, _, describer, method_cfg in methods:
            rep = evaluate(pairs, describer(), method_cfg, benchmark=bench, gt_info=lookup, on_missing_info="rmse",
                           features_name=name, progress=progress)
            s = rep.summary(samples_n)
            row[name] = {k: s[k] for k in _KEYS_3DMATCH}
        results[bench] = {"pairs": n, "samples": samples_n, **row}
        log(f"[eval] {bench} synthetic test ({n} pairs, {samples_n} samples), RR (IR): " + "  |  ".join(
            f"{label} {100 * row[name]['RR_pairs']:.1f}% ({100 * row[name]['IR']:.1f}%)"
            for name, label, _, _ in methods))
    return results


def versus_fpfh_kitti(params, cfg: Config, test_source: Callable[[float], Any], max_pairs: int | None = None, *,
                      progress: bool = False, log: Callable = quiet) -> dict[str, Any]:
    """``{"samples", "pairs", "gmonet": {samples: {RR, ...}}, "fpfh": {...}}`` under the KITTI criterion;
    ``test_source(voxel)`` gives the test pairs read at that input voxel."""

    kitti = get_config("kitti")
    out: dict = {"samples": list(cfg.eval.samples)}
    n = 0
    for name, describer, voxel, ecfg in (
        ("gmonet", NetworkDescriber(params, cfg), cfg.data.voxel_size, cfg.eval),
        ("fpfh", FPFHDescriber(kitti.data.voxel_size), kitti.data.voxel_size,
         kitti.eval.replace(samples=cfg.eval.samples)),
    ):
        source = test_source(voxel)
        n = len(source) if max_pairs is None else min(max_pairs, len(source))
        out["pairs"] = n
        rep = evaluate([source[i] for i in range(n)], describer, ecfg, benchmark="synthetic KITTI test",
                       criterion="kitti", features_name=name, progress=progress)
        res = kitti_results(rep)["results"]
        out[name] = {k: {m: res[k][m] for m in _KEYS_KITTI} for k in res}
    top = str(max(cfg.eval.samples))
    log(f"[eval] synthetic KITTI test ({n} pairs, {top} samples): GMONet RR {100 * out['gmonet'][top]['RR_pairs']:.1f}%"
        f" vs FPFH+RANSAC RR {100 * out['fpfh'][top]['RR_pairs']:.1f}%   (IR {100 * out['gmonet'][top]['IR']:.1f}% "
        f"vs {100 * out['fpfh'][top]['IR']:.1f}%)")
    return out


def kitti_results(report) -> dict:
    """``report.to_json()`` with ``RTE_cm`` added next to each RTE (m), and the criterion named."""
    result = report.to_json()
    for row in result["results"].values():
        row["RTE_cm"] = 100.0 * row["RTE"]
        row["RTE_cm_std"] = 100.0 * row["RTE_std"]
    result["criterion"] = "kitti: RRE < 5 deg and RTE < 2 m"
    return result
