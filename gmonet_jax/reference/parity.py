"""The block-by-block parity harness: our network against the reference's recorded outputs on a reference folder.

:func:`compare_folder` is everything ``experiments.compare_reference`` reports: import the folder's snapshot
(:mod:`gmonet_jax.reference.weights`), run our network on the reference's stacked pyramid and compare every tap
(backbone blocks, decoder, geometric-embedding rows, transformer outputs, coarse and fine features), the coarse
matching and the device estimator; with ``pipeline``, also our own pyramid of the input clouds
(:mod:`gmonet_jax.reference.pyramid`) and the GT patch overlaps (:mod:`gmonet_jax.reference.overlaps`).
:func:`compare_fine_matching` checks the reference layout's fine matching and LGR on the folder's own patches.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.config import Config
from gmonet_jax.data.batch import Batch, PairSample
from gmonet_jax.data.labels import superpoint_patches
from gmonet_jax.data.loader import make_batch
from gmonet_jax.errors import InputError
from gmonet_jax.model import attention, gmonet
from gmonet_jax.model.backbone import _stage_layers, reference_block_name
from gmonet_jax.reference.folder import fixture_alpha, preset_from_meta, read_folder
from gmonet_jax.reference.overlaps import compare_gt_node_corr
from gmonet_jax.reference.pyramid import batch_from_stacked, compare_pyramid, network_batch
from gmonet_jax.reference.weights import import_state_dict
from gmonet_jax.registration.device import register_lgr
from gmonet_jax.registration.lgr import LGRConfig, coarse_matches, lgr, reference_patch_matching

__all__ = ["coarse_matching", "compare_fine_matching", "compare_folder", "reference_embedding"]


def coarse_matching(ref_feats: np.ndarray, src_feats: np.ndarray, num_correspondences: int,
                    dual_normalization: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference's eval-mode superpoint matching (``registration.lgr.coarse_matches``) evaluated in float64
    on all superpoints: (ref indices, src indices, scores), best first."""
    with jax.enable_x64(True):
        r, s = jnp.asarray(ref_feats, jnp.float64), jnp.asarray(src_feats, jnp.float64)
        ri, si, sc = coarse_matches(r, s, jnp.ones(len(r), bool), jnp.ones(len(s), bool), num_correspondences,
                                    dual_normalization)
        return np.asarray(ri, np.int64), np.asarray(si, np.int64), np.asarray(sc, np.float64)


def reference_embedding(params: dict, points: np.ndarray, cfg, rows: int, state_dict=None) -> np.ndarray:
    """Rows ``0..rows-1`` of the geometric structure embedding as the reference computes it (with the
    projection biases our model omits, taken from ``state_dict`` when given)."""
    pts = jnp.asarray(points, jnp.float32)
    r = attention.geometric_embedding(params["transformer"]["embedding"], pts, jnp.asarray(len(points)),
                                      cfg.replace(embed_method="exact"))
    r = np.asarray(r[:rows])
    if state_dict is not None:
        for key in ("transformer.embedding.proj_d.bias", "transformer.embedding.proj_a.bias"):
            if key in state_dict:
                r = r + np.asarray(state_dict[key], np.float32)
    return r


def _rel(ours: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        raise InputError(f"shape {ours.shape} vs the reference's {ref.shape}")
    err = float(np.max(np.abs(ours - ref))) if ours.size else 0.0
    scale = float(np.max(np.abs(ref))) if ref.size else 0.0
    return {"max_abs": err, "rel": err / scale if scale > 0 else err}


def _network_tapper(params: dict, m):
    """-> ``taps(batch, perms=None)``: (our value of every reference tap in the reference's stacked row order, the
    two clouds' coarse features, seconds, the network's ``Outputs``). ``perms``: per level and cloud, our row of
    each reference row."""
    L, cl, fl = m.num_stages, m.num_stages - 1, m.fine_level
    params_j = jax.tree.map(jnp.asarray, params)
    run = jax.jit(lambda p, b: _apply_with_taps(p, b, m))

    def taps(batch, perms=None):
        t0 = time.perf_counter()
        out, ours = jax.device_get(run(params_j, jax.tree.map(jnp.asarray, batch)))
        seconds = time.perf_counter() - t0
        lengths = np.asarray(batch.lengths)

        def rows(x, level):
            per = [np.asarray(x[c, : lengths[c, level]]) for c in range(2)]
            if perms is not None:
                per = [per[c][perms[level][c]] for c in range(2)]
            return np.concatenate(per, axis=0), per

        values = {}
        for name, _, _, level, _ in _stage_layers(m):
            values[f"backbone.{reference_block_name(name)}"] = rows(ours[name], level)[0]
        for level in range(L - 2, fl - 1, -1):
            values[f"backbone.decoder{level + 1}"] = rows(ours[f"dec{level}"], level)[0]
        _, tr = rows(ours["transformer"], cl)
        values["transformer.0"], values["transformer.1"] = tr[0][None], tr[1][None]
        _, cf = rows(out.coarse_feats, cl)
        values["out.ref_feats_c"], values["out.src_feats_c"] = cf
        _, ff = rows(ours[f"dec{fl}"], fl)
        values["out.ref_feats_f"], values["out.src_feats_f"] = ff
        return values, cf, seconds, out

    return taps


def _tap_errors(values: dict, taps: dict) -> dict[str, dict[str, float]]:
    return {key: _rel(value, taps[key]) for key, value in values.items() if key in taps}


def _embedding_taps(params, ref_batch: Batch, m, taps: dict, sd) -> dict[str, np.ndarray]:
    """The embedding rows as the reference computes them (with the biases our attention omits: they cancel)."""
    cl, out = m.num_stages - 1, {}
    for c, side in enumerate(("ref", "src")):
        key = f"embedding_{side}_rows16"
        if key in taps:
            n = int(ref_batch.lengths[c, cl])
            out[key] = reference_embedding(params, ref_batch.points[cl][c, :n], m, taps[key].shape[0], sd)
    return out


def _coarse_agreement(coarse, taps: dict, meta: dict) -> dict[str, Any]:
    """Our top-k superpoint matches from our coarse features against the reference's (ties aside)."""
    k = len(taps["out.ref_node_corr_indices"])
    dual = bool(meta.get("coarse_matching", {}).get("dual_normalization", True))
    ri, si, sc = coarse_matching(coarse[0], coarse[1], k, dual)
    ref_pairs = np.stack([taps["out.ref_node_corr_indices"], taps["out.src_node_corr_indices"]], 1)
    return _set_agreement(np.stack([ri, si], 1), ref_pairs, sc)


def _pipeline_report(ours_batch: Batch, ref_batch: Batch, inputs: dict, taps: dict, cfg: Config, network_taps
                     ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Our own pyramid of the two input clouds against the reference's (point sets, row sets), the taps through
    it (informative), and the GT superpoint correspondences when the folder has them."""
    L, fl = cfg.model.num_stages, cfg.model.fine_level
    pyr, perms = compare_pyramid(ours_batch, inputs, L)
    pvalues, _, _, outputs = network_taps(network_batch(ours_batch, fl), perms)
    pyr["taps"] = _tap_errors(pvalues, taps)
    pyr["max_rel"] = max(v["rel"] for v in pyr["taps"].values())
    gt = None
    if "out.gt_node_corr_indices" in taps:
        ref_points = [[ref_batch.points[lv][c, : ref_batch.lengths[c, lv]] for c in range(2)] for lv in range(L)]
        gt = compare_gt_node_corr(ours_batch, perms, taps, fl, cfg.data.matching_radius, cfg.data.patch_k, ref_points)
    return pyr, gt, outputs


def _pyramid_patches(batch: Batch, cfg: Config, num_rows: int) -> np.ndarray:
    """Our superpoint patches (``data.labels.superpoint_patches``) of a batch's own pyramid, (2, num_rows, k)
    padded with each cloud's fine count (the reference's stacked pyramid comes without patches)."""
    fl, cl = cfg.model.fine_level, cfg.model.num_stages - 1
    out = np.empty((2, num_rows, cfg.data.patch_k), np.int32)
    for c in range(2):
        nf, nc = (int(batch.lengths[c, lv]) for lv in (fl, cl))
        out[c] = nf
        out[c, :nc] = superpoint_patches(np.asarray(batch.points[fl][c, :nf]), np.asarray(batch.points[cl][c, :nc]),
                                         cfg.data.patch_k)
    return out


def _registration_report(outputs, patches: np.ndarray, lengths: np.ndarray, taps: dict, cfg: Config,
                         tolerance: float) -> dict[str, Any]:
    """The reference layout's estimator on device (``eval.lgr_grouping = "reference"``:
    ``registration.lgr.register_reference``: coarse matching, learnable OT with dustbin, mutual top-k, LGR) from
    our network's outputs and patches, against the reference's correspondences and estimated transform."""
    fl = cfg.model.fine_level
    res, corr = jax.device_get(register_lgr(jax.tree.map(jnp.asarray, outputs), jnp.asarray(patches),
                                            jnp.asarray(lengths), fl, LGRConfig.from_eval(cfg.eval)))
    keep = np.asarray(corr.weights).reshape(-1) > 0
    ours_ref, ours_src = (np.asarray(x).reshape(-1, 3)[keep] for x in (corr.ref, corr.src))
    a, c = _point_pairs(ours_ref, ours_src), _point_pairs(taps["out.ref_corr_points"], taps["out.src_corr_points"])
    out = {"correspondences": int(keep.sum()), "reference_correspondences": len(c),
           "jaccard": len(a & c) / max(len(a | c), 1), "lgr_ok": bool(res.ok), "num_inliers": int(res.num_inliers),
           "estimated_transform": _rel(np.asarray(res.transform), taps["out.estimated_transform"])}
    out["ok"] = bool(out["jaccard"] >= 0.98 and out["estimated_transform"]["rel"] <= 10 * tolerance)
    return out


def _point_pairs(ref: np.ndarray, src: np.ndarray) -> set[tuple]:
    """Correspondences as a set of rounded (ref point, src point) rows (ties of a top-k may differ)."""
    return {tuple(np.round(np.r_[a, c], 5)) for a, c in zip(np.asarray(ref), np.asarray(src), strict=True)}


def _checks(result: dict[str, Any], tolerance: float, pipeline: bool) -> dict[str, bool]:
    checks = {"taps": result["max_rel"] <= tolerance,
              "coarse_matching": result.get("coarse_matching", {}).get("ok", True),
              "fine_matching": result.get("fine_matching", {}).get("ok", True),
              "registration": result.get("registration", {}).get("ok", True)}
    if pipeline:
        checks["pyramid"] = all(lv.get(kind, {}).get("other", 0) == 0 and lv["max_point_error_rel"] <= 1e-6
                                for lv in result["pipeline"]["levels"]
                                for kind in ("neighbors", "subsampling", "upsampling"))
        checks["gt_node_corr"] = result.get("gt_node_corr", {}).get("ok", True)
    return checks


def compare_folder(folder, *, tolerance: float = 1e-4, pipeline: bool = True) -> dict[str, Any]:
    """Everything ``experiments.compare_reference`` reports for one reference folder (layout of
    ``shared/reference/*``: ``snapshot.pth.tar``, ``inputs.npz``, ``taps.npz``, ``meta.json``).

    Phases: import the snapshot; our network on the reference's pyramid (every tap, the embedding as the reference
    computes it, the coarse matching); with ``pipeline``, our own pyramid of the input clouds against the
    reference's; the fine matching and LGR on the folder's own patches; the checks against ``tolerance``."""
    folder = Path(folder)
    meta, inputs, taps, sd = read_folder(folder)
    preset = preset_from_meta(meta, inputs)
    cfg, params, report = import_state_dict(sd, preset, source=str(folder / "snapshot.pth.tar"))
    m = cfg.model
    result: dict[str, Any] = {
        "reference": str(folder),
        "config": {"preset": preset.name, "stages": m.num_stages, "init_dim": m.init_dim, "hidden_dim": m.hidden_dim},
        "import": {"mapped": len(report.mapped), "unused": report.unused, "fresh": report.fresh}}
    network_taps = _network_tapper(params, m)
    ref_batch = batch_from_stacked(inputs, m.num_stages, inputs.get("transform"))
    ours_batch = None
    if pipeline:
        sample = PairSample(src=inputs["src_points"], ref=inputs["ref_points"], transform=inputs["transform"],
                            meta={"scene": "reference", "src_id": 1, "ref_id": 0})
        ours_batch = make_batch(sample, cfg.data, training=False)
    values, coarse, result["seconds_reference_pyramid"], ref_outputs = network_taps(
        network_batch(ref_batch, m.fine_level, like=ours_batch))
    values.update(_embedding_taps(params, ref_batch, m, taps, sd))
    result["taps"] = _tap_errors(values, taps)
    result["max_rel"] = max(v["rel"] for v in result["taps"].values())
    if "out.ref_node_corr_indices" in taps:
        result["coarse_matching"] = _coarse_agreement(coarse, taps, meta)
    registers = "out.estimated_transform" in taps and cfg.eval.lgr_grouping == "reference"
    if registers:  # the reference's pyramid, with our patches of it
        patches = _pyramid_patches(ref_batch, cfg, ref_outputs.coarse_mask.shape[1])
        result["registration"] = _registration_report(ref_outputs, patches, ref_batch.lengths, taps, cfg, tolerance)
    if pipeline:
        result["pipeline"], gt, outputs = _pipeline_report(ours_batch, ref_batch, inputs, taps, cfg, network_taps)
        if gt is not None:
            result["gt_node_corr"] = gt
        if registers:  # informative: rows near tied neighbourhoods of our pyramid differ
            result["pipeline"]["registration"] = _registration_report(outputs, ours_batch.patches, ours_batch.lengths,
                                                                      taps, cfg, tolerance)
    if "out.matching_scores" in taps and "fine_matching" in meta:
        fine = compare_fine_matching(folder, state_dict=sd)
        fine["ok"] = bool(fine["log_assignment"]["rel"] <= tolerance and fine["jaccard"] >= 0.99
                          and fine["estimated_transform"]["rel"] <= 10 * tolerance)
        result["fine_matching"] = fine
    result["tolerance"] = tolerance
    result["checks"] = _checks(result, tolerance, pipeline)
    result["ok"] = all(result["checks"].values())
    return result


def _apply_with_taps(params, batch, model_cfg):

    taps: dict = {}
    out = gmonet.apply(params, batch, model_cfg, taps=taps)
    return out, taps


def _set_agreement(ours: np.ndarray, ref: np.ndarray, scores: np.ndarray) -> dict[str, Any]:
    """Two top-k lists of index pairs as sets: equal, or differing only in entries tied with the k-th score."""
    a, b = set(map(tuple, ours.tolist())), set(map(tuple, ref.tolist()))
    common = len(a & b)
    kth = float(scores[-1]) if len(scores) else 0.0
    # entries of ours not in the reference's list must sit at the cut-off score (a tie), else it is a real mismatch
    extra = [float(s) for (i, j), s in zip(ours.tolist(), scores, strict=True) if (i, j) not in b]
    ties = all(abs(s - kth) <= 1e-5 * max(abs(kth), 1e-30) for s in extra)
    return {"k": len(ref), "common": common, "only_ours": len(a - b), "only_reference": len(b - a),
            "ok": bool(common == len(b) or ties)}


def compare_fine_matching(folder, state_dict: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
    """The reference's fine matching and LGR (``registration.lgr``: log-domain OT with dustbin, top-k selection,
    count-scored LGR) on a reference folder's own coarse matches, patches and fine features, against its taps.

    The inputs are the reference's (``out.*_node_corr_knn_points/masks``, the fine features ``out.*_feats_f``
    gathered at the patch points, ``optimal_transport.alpha``, the ``fine_matching`` settings of ``meta.json``),
    so this checks the matching stage alone. Returns the relative error of the log assignment on real entries,
    the agreement of the selected correspondences (``jaccard``; ties in the top-k may differ), the relative errors
    of their points and scores when the sets are equal, and of the estimated transform. ``state_dict``: the
    folder's tensors when already read (default: ``state_dict.npz`` when the folder has one, else the snapshot)."""

    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text())
    fm = meta["fine_matching"]
    iters = int(meta.get("model_cfg", {}).get("num_sinkhorn_iterations", 100))
    with np.load(folder / "taps.npz", allow_pickle=False) as z:
        taps = {k: z[k] for k in z.files}
    with np.load(folder / "inputs.npz", allow_pickle=False) as z:
        fine_level = 1  # the reference's fine level
        pts, lengths = z[f"points_{fine_level}"], z[f"lengths_{fine_level}"]
    alpha = fixture_alpha(folder, state_dict)
    clouds = {"ref": pts[: lengths[0]], "src": pts[lengths[0]: lengths[0] + lengths[1]]}
    feats = {}
    for side in ("ref", "src"):
        knn, mask = taps[f"out.{side}_node_corr_knn_points"], taps[f"out.{side}_node_corr_knn_masks"]
        d, idx = cKDTree(clouds[side]).query(knn.reshape(-1, 3))
        rows = taps[f"out.{side}_feats_f"][idx].reshape(knn.shape[:2] + (-1,))
        if not np.all(d.reshape(mask.shape)[mask] < 1e-6):
            raise InputError(f"{folder}: a {side} patch point is not a fine point of inputs.npz")
        feats[side] = np.where(mask[..., None], rows, 0.0).astype(np.float32)
    rm, sm = (taps[f"out.{s}_node_corr_knn_masks"] for s in ("ref", "src"))
    knn_r, knn_s = taps["out.ref_node_corr_knn_points"], taps["out.src_node_corr_knn_points"]
    match = reference_patch_matching(jnp.asarray(knn_r), jnp.asarray(feats["ref"]), jnp.asarray(rm),
                                     jnp.asarray(knn_s), jnp.asarray(feats["src"]), jnp.asarray(sm), alpha,
                                     topk=int(fm["topk"]), threshold=float(fm["confidence_threshold"]),
                                     mutual=bool(fm["mutual"]), iters=iters)
    log_assign = np.asarray(match.log_assignment)
    want = taps["out.matching_scores"]
    with_bin = lambda m: np.concatenate([np.asarray(m), np.ones((len(want), 1), bool)], 1)  # noqa: E731
    real = with_bin(rm)[:, :, None] & with_bin(sm)[:, None, :]  # real points and the dustbins
    ot_err = _rel(log_assign[real], want[real])
    # the selected slots in the reference's order (torch.nonzero: patch pair, then row-major within it)
    w = np.asarray(match.weights)
    b, slot = np.nonzero(w > 0)
    order = np.lexsort((np.asarray(match.index)[b, slot], b))
    b, slot = b[order], slot[order]
    ours_ref, ours_src, ours_w = (np.asarray(match.ref)[b, slot], np.asarray(match.src)[b, slot], w[b, slot])
    a, c = _point_pairs(ours_ref, ours_src), _point_pairs(taps["out.ref_corr_points"], taps["out.src_corr_points"])
    out = {"reference": str(folder), "log_assignment": ot_err, "correspondences": int(len(b)),
           "reference_correspondences": int(len(taps["out.ref_corr_points"])),
           "jaccard": len(a & c) / max(len(a | c), 1)}
    if len(b) == len(taps["out.ref_corr_points"]):
        out["ref_corr_points"] = _rel(ours_ref, taps["out.ref_corr_points"])
        out["src_corr_points"] = _rel(ours_src, taps["out.src_corr_points"])
        out["corr_scores"] = _rel(ours_w, taps["out.corr_scores"])
    # LGR on the selected correspondences, one group per patch pair (the reference's chunks)
    res = lgr(match.src, match.ref, match.weights, acceptance_radius=float(fm["acceptance_radius"]),
              num_refinements=int(fm["num_refinement_steps"]), min_inliers=1)
    est = np.asarray(res.transform)
    out["estimated_transform"] = _rel(est, taps["out.estimated_transform"])
    out["lgr_ok"] = bool(res.ok)
    return out
