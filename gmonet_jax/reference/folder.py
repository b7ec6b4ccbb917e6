"""A reference folder (``shared/reference/*``: ``snapshot.pth.tar``, ``inputs.npz``, ``taps.npz``, ``meta.json``,
optionally ``state_dict.npz``): its files, our config for its ``meta.json`` and its fine-matching dustbin score.
``../shared/reference/README.md`` describes the layout."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from gmonet_jax.config import Config, get_config
from gmonet_jax.errors import InputError
from gmonet_jax.reference.weights import check_state_dict_shapes
from gmonet_jax.torch_checkpoint import load_state_dict

__all__ = ["fixture_alpha", "preset_from_meta", "read_folder"]


def preset_from_meta(meta: Mapping[str, Any], inputs: Mapping[str, np.ndarray] | None = None) -> Config:
    """Our config for a reference folder's ``meta.json`` (backbone / geotransformer / model_cfg sections): the
    3DMatch preset for 4 stages, KITTI's for 5, with the fixture's voxel, radii, sigmas, groups, heads,
    neighbour limits, patch size and matching radius; widths are then read off the state_dict."""

    bb, gt = meta["backbone"], meta["geotransformer"]
    stages = int(bb["num_stages"])
    base = get_config("geotransformer_3dmatch" if stages == 4 else "geotransformer_kitti")  # the reference's
    # fine level (the second), its decoder and KPConv conventions; named after the benchmark below
    mc = meta.get("model_cfg", {})
    data = base.data.replace(
        voxel_size=float(bb["init_voxel_size"]), num_stages=stages, base_radius=float(bb["base_radius"]),
        neighbor_limits=tuple(int(v) for v in meta["neighbor_limits"]),
        matching_radius=float(mc.get("ground_truth_matching_radius", base.data.matching_radius)),
        patch_k=int(mc.get("num_points_in_patch", base.data.patch_k)), augment=False, voxelize_input=False)
    if inputs is not None:  # budgets that fit the fixture's pyramid (ours may differ by a few points per level)
        n0 = int(max(len(inputs["ref_points"]), len(inputs["src_points"])))
        tight = tuple(-(-int(np.max(inputs[f"lengths_{i}"]) * 5 // 4) // 64) * 64 for i in range(stages))
        data = data.replace(point_limit=n0, budget_ladder=(tight, (-(-n0 // 64) * 64,) * stages))
    model = base.model.replace(
        num_stages=stages, kernel_size=int(bb["kernel_size"]), init_radius=float(bb["init_radius"]),
        init_sigma=float(bb["init_sigma"]), group_norm=int(bb["group_norm"]), input_dim=int(bb["input_dim"]),
        num_heads=int(gt["num_heads"]), sigma_d=float(gt["sigma_d"]), sigma_a=float(gt["sigma_a"]),
        angle_k=int(gt["angle_k"]), reduction_a=str(gt["reduction_a"]), blocks=tuple(gt["blocks"]),
        hidden_dim=int(gt["hidden_dim"]), output_dim=int(gt["output_dim"]),
        transformer_input_dim=int(gt["input_dim"]), init_dim=int(bb["init_dim"]), fine_dim=int(bb["output_dim"]),
        encoder_channels=tuple(int(bb["init_dim"]) * 2 ** (i + 1) for i in range(stages)))
    fm, cm = meta.get("fine_matching", {}), meta.get("coarse_matching", {})
    ev = base.eval  # the reference's estimator with the folder's settings (eval.lgr_grouping "reference")
    ev = ev.replace(lgr_num_coarse=int(cm.get("num_correspondences", ev.lgr_num_coarse)),
                    lgr_topk=int(fm.get("topk", ev.lgr_topk)),
                    lgr_confidence=float(fm.get("confidence_threshold", ev.lgr_confidence)),
                    lgr_mutual=bool(fm.get("mutual", ev.lgr_mutual)),
                    lgr_acceptance_radius=float(fm.get("acceptance_radius", ev.lgr_acceptance_radius)),
                    lgr_refinements=int(fm.get("num_refinement_steps", ev.lgr_refinements)),
                    lgr_ot_iters=int(mc.get("num_sinkhorn_iterations", ev.lgr_ot_iters)))
    return base.replace(name="reference_" + ("3dmatch" if stages == 4 else "kitti"), data=data, model=model,
                        eval=ev)


_FOLDER_FILES = ("snapshot.pth.tar", "inputs.npz", "taps.npz", "meta.json")


def read_folder(folder: Path) -> tuple[dict, dict, dict, dict]:
    """(meta, inputs, taps, state_dict) of a reference folder; InputError naming a missing file."""
    for name in _FOLDER_FILES:
        if not (folder / name).is_file():
            raise InputError(f"{folder}: no {name} (a reference folder holds {', '.join(_FOLDER_FILES)})")
    meta = json.loads((folder / "meta.json").read_text())
    with np.load(folder / "inputs.npz", allow_pickle=False) as z:
        inputs = {k: z[k] for k in z.files}
    with np.load(folder / "taps.npz", allow_pickle=False) as z:
        taps = {k: z[k] for k in z.files}
    snapshot = folder / "snapshot.pth.tar"
    sd = load_state_dict(snapshot, check=lambda infos: check_state_dict_shapes(infos, str(snapshot)))
    return meta, inputs, taps, sd


def fixture_alpha(folder: Path, state_dict: Mapping[str, np.ndarray] | None = None) -> float:
    """``optimal_transport.alpha`` of a reference folder: from ``state_dict`` when given, else its optional
    ``state_dict.npz``, else ``snapshot.pth.tar`` (which holds the same tensors); InputError when none has it."""
    if state_dict is None:
        npz = folder / "state_dict.npz"
        if npz.is_file():
            with np.load(npz, allow_pickle=False) as z:
                state_dict = {"optimal_transport.alpha": z["optimal_transport.alpha"]} \
                    if "optimal_transport.alpha" in z.files else {}
            source = npz
        else:
            source = folder / "snapshot.pth.tar"
            state_dict = load_state_dict(source)
    else:
        source = folder / "snapshot.pth.tar"
    if "optimal_transport.alpha" not in state_dict:
        raise InputError(f"{source}: no tensor 'optimal_transport.alpha' (the reference's fine-matching dustbin "
                         "score)")
    value = np.asarray(state_dict["optimal_transport.alpha"])
    if value.size != 1:
        raise InputError(f"{source}: tensor 'optimal_transport.alpha' has shape {value.shape}, expected a scalar")
    return float(value.reshape(()))
