"""Realism statistics of synthetic and real 3DMatch fragments (point counts, depth, planarity, overlaps), the
relative poses of their pairs per overlap band (:func:`pair_statistics`) and a preview picture of a generated
scene (:func:`render_preview`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from gmonet_jax.data.sources import load_3dmatch_metadata
from gmonet_jax.data.synthetic.config import INFO_FILE, SPLIT_DIR
from gmonet_jax.data.synthetic.dataset import read_poses
from gmonet_jax.geometry import apply_transform

PLANAR_K = 30
PLANAR_THRESHOLD = 0.01
OVERLAP_BINS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
BANDS = {"3DMatch": (0.3, 1.0), "3DLoMatch": (0.1, 0.3)}  # [lo, hi) overlap bands of pair_statistics


def planar_fraction(points: np.ndarray, k: int = PLANAR_K, threshold: float = PLANAR_THRESHOLD) -> float:
    """Fraction of points whose k-NN neighbourhood is planar.

    For each point, the eigenvalues l1 <= l2 <= l3 of the covariance of its k nearest neighbours (itself
    included) give the surface variation l1 / (l1 + l2 + l3) (0 on a perfect plane, 1/3 for isotropic
    scatter); a point is planar when it is below ``threshold``.
    """
    pts = np.asarray(points, np.float64)
    if len(pts) < k:
        raise ValueError(f"planar_fraction: need at least k={k} points, got {len(pts)}")
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]  # (N, k, 3)
    nb = nb - nb.mean(1, keepdims=True)
    cov = nb.transpose(0, 2, 1) @ nb / k
    ev = np.linalg.eigvalsh(cov)  # ascending
    variation = ev[:, 0] / np.maximum(ev.sum(1), 1e-18)
    return float(np.mean(variation < threshold))


def cloud_statistics(fragments: list[np.ndarray], overlaps: list[float]) -> dict[str, Any]:
    """Per-fragment point counts, depth, planar fraction and the overlap histogram of a set of pairs."""
    counts = np.array([len(f) for f in fragments])
    planar = np.array([planar_fraction(f) for f in fragments])
    depth = np.array([float(np.median(f[:, 2])) for f in fragments])
    extent = np.array([float(np.linalg.norm(np.percentile(f, 95, 0) - np.percentile(f, 5, 0))) for f in fragments])
    hist, _ = np.histogram(np.asarray(overlaps, np.float64), bins=np.asarray(OVERLAP_BINS))
    return {
        "fragments": int(len(fragments)), "pairs": int(len(overlaps)),
        "points_mean": float(counts.mean()), "points_median": float(np.median(counts)),
        "points_min": int(counts.min()), "points_max": int(counts.max()),
        "planar_fraction_mean": float(planar.mean()), "planar_fraction_min": float(planar.min()),
        "planar_fraction_max": float(planar.max()),
        "median_depth_mean": float(depth.mean()), "extent_5_95_mean": float(extent.mean()),
        "overlap_bins": list(OVERLAP_BINS), "overlap_hist": [int(h) for h in hist],
        "overlap_mean": float(np.mean(overlaps)) if len(overlaps) else float("nan"),
    }


def rotation_angle_deg(transforms: np.ndarray) -> np.ndarray:
    """(P, 4, 4) rigid transforms -> (P,) rotation angles in degrees (geodesic: arccos((tr R - 1) / 2))."""
    r = np.asarray(transforms, np.float64).reshape(-1, 4, 4)[:, :3, :3]
    return np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)))


def pair_statistics(transforms, overlaps, bands: dict[str, tuple[float, float]] | None = None) -> dict[str, Any]:
    """Per overlap band the number of pairs and the distribution of their relative poses: rotation angle (median,
    90th percentile, mean; degrees) and translation length (median; m) of the ref <- src transforms.

    bands: name -> [lo, hi) (default: the 3DMatch band [0.3, 1] and the 3DLoMatch band [0.1, 0.3); an overlap of
    exactly 1 counts as 3DMatch).
    """
    bands = dict(BANDS) if bands is None else bands
    t = np.asarray(transforms, np.float64).reshape(-1, 4, 4)
    ov = np.asarray(overlaps, np.float64).reshape(-1)
    if len(t) != len(ov):
        raise ValueError(f"pair_statistics: {len(t)} transforms but {len(ov)} overlaps")
    angle, shift = rotation_angle_deg(t), np.linalg.norm(t[:, :3, 3], axis=1)
    out = {}
    for name, (lo, hi) in bands.items():
        m = (ov >= lo) & ((ov < hi) | ((hi >= 1.0) & (ov <= 1.0)))
        a = angle[m]
        out[name] = {"pairs": int(m.sum()),
                     "rotation_median_deg": float(np.median(a)) if m.any() else float("nan"),
                     "rotation_p90_deg": float(np.percentile(a, 90)) if m.any() else float("nan"),
                     "rotation_mean_deg": float(a.mean()) if m.any() else float("nan"),
                     "translation_median_m": float(np.median(shift[m])) if m.any() else float("nan")}
    return out


def synthetic_statistics(root: str | Path, split: str = "test", max_fragments: int | None = 40) -> dict[str, Any]:
    """:func:`cloud_statistics` of a generated split ("train", "val" or "test": 3DMatch + 3DLoMatch pairs), with
    the relative poses of all its pairs per band (:func:`pair_statistics`, in the bands the dataset was made with)
    under ``"bands"``."""
    root = Path(root)
    names = {"train": ["train"], "val": ["val"], "test": ["3DMatch", "3DLoMatch"]}
    if split not in names:
        raise ValueError(f"unknown split {split!r}; choose one of {sorted(names)}")
    records = [r for n in names[split] for r in load_3dmatch_metadata(root / "metadata" / f"{n}.pkl")]
    if not records:
        raise ValueError(f"{root}: the {split} split has no pairs (generated with 0 {split} scenes?)")
    paths = sorted({p for r in records for p in (r["ref_path"], r["src_path"])})
    if max_fragments is not None and len(paths) > max_fragments:
        paths = [paths[k] for k in np.linspace(0, len(paths) - 1, max_fragments).round().astype(int)]
    frags = [np.load(root / "data" / p) for p in paths]
    out = cloud_statistics(frags, [r["overlap"] for r in records])
    cfg = json.loads((root / INFO_FILE).read_text())["config"] if (root / INFO_FILE).is_file() else {}
    bands = {"3DMatch": tuple(cfg.get("high_band", BANDS["3DMatch"])),
             "3DLoMatch": tuple(cfg.get("low_band", BANDS["3DLoMatch"]))}
    out["bands"] = pair_statistics(np.stack([r["transform"] for r in records]), [r["overlap"] for r in records],
                                   bands)
    return out


def real_statistics(folder: str | Path) -> dict[str, Any]:
    """:func:`cloud_statistics` of the real 3DMatch pair files ``<scene>__<ref>__<src>.npz`` in ``folder``."""
    files = sorted(Path(folder).glob("*__*__*.npz"))
    if not files:
        raise FileNotFoundError(f"no 3DMatch pair files <scene>__<ref>__<src>.npz in {folder}")
    frags: dict[tuple[str, int], np.ndarray] = {}
    overlaps, transforms = [], []
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            scene = str(z["scene"])
            frags.setdefault((scene, int(z["ref_id"])), z["ref"])
            frags.setdefault((scene, int(z["src_id"])), z["src"])
            overlaps.append(float(z["overlap"]))
            transforms.append(np.asarray(z["transform"], np.float64))
    out = cloud_statistics([frags[k] for k in sorted(frags)], overlaps)
    out["bands"] = pair_statistics(np.stack(transforms), overlaps)
    return out


def render_preview(root: str | Path, png: str | Path, scene: str | None = None, max_points: int = 60000) -> Path:
    """Save a picture of one generated scene (all its fragments fused, top view and side view, coloured by
    height) and of one 3DMatch and one 3DLoMatch pair (ref blue, src orange, src moved by the GT transform)."""
    import matplotlib  # slow

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # slow

    root = Path(root)
    info = json.loads((root / INFO_FILE).read_text())
    test = [r for n in ("3DMatch", "3DLoMatch") for r in load_3dmatch_metadata(root / "metadata" / f"{n}.pkl")]
    train = load_3dmatch_metadata(root / "metadata" / "train.pkl")
    records = test or train
    if not records:
        raise ValueError(f"{root}: no pairs to preview")
    scene = scene or records[0]["scene"]
    split = info["scenes"][scene]["split"] if scene in info["scenes"] else None
    if split is None:
        raise ValueError(f"unknown scene {scene!r}; scenes: {sorted(info['scenes'])}")
    folder = root / "data" / SPLIT_DIR[split] / scene
    poses = read_poses(folder / "poses.log")
    world = np.concatenate([apply_transform(np.load(folder / f"cloud_bin_{k}.npy").astype(np.float64), p)
                            for k, p in enumerate(poses)])
    world = world[np.random.default_rng(0).permutation(len(world))[:max_points]]
    fig = plt.figure(figsize=(16, 9))
    ax = fig.add_subplot(2, 3, 1)
    low = world[world[:, 2] < 2.0]  # drop the ceiling
    above = low[low[:, 2] > 0.04]  # and the floor in the top view
    ax.scatter(above[:, 0], above[:, 1], c=above[:, 2], s=0.3, cmap="viridis")
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], "r.-", lw=0.8, ms=3)
    ax.quiver(poses[:, 0, 3], poses[:, 1, 3], poses[:, 0, 2], poses[:, 1, 2], color="r", scale=15, width=0.004)
    ax.set_aspect("equal")
    ax.set_title(f"{scene} ({info['scenes'][scene]['layout']}): top view without floor/ceiling,\n"
                 "colour = height; camera path and view directions in red", fontsize=9)
    ax = fig.add_subplot(2, 3, 2, projection="3d")
    ax.scatter(low[:, 0], low[:, 1], low[:, 2], c=low[:, 2], s=0.2, cmap="viridis")
    ax.view_init(elev=35, azim=-60)
    ax.set_title("all fragments fused in the world frame (no ceiling)", fontsize=9)
    frag0 = np.load(folder / "cloud_bin_0.npy")
    ax = fig.add_subplot(2, 3, 3)
    ax.scatter(frag0[:, 0], -frag0[:, 1], c=frag0[:, 2], s=0.3, cmap="turbo")
    ax.set_aspect("equal")
    ax.set_title(f"cloud_bin_0 seen from its camera ({len(frag0)} points, colour = depth)", fontsize=9)
    for col, bench in enumerate(("3DMatch", "3DLoMatch")):
        recs = [r for r in test if r["scene"] == scene] if test else []
        recs = [r for r in recs if (r["overlap"] >= 0.3) == (bench == "3DMatch")] or records[:1]
        r = recs[len(recs) // 2]
        ref = np.load(root / "data" / r["ref_path"])
        src = apply_transform(np.load(root / "data" / r["src_path"]).astype(np.float64), r["transform"])
        ax = fig.add_subplot(2, 3, 4 + col)
        for pts, c, name in ((ref, "tab:blue", "ref"), (src, "tab:orange", "src (GT-aligned)")):
            p = pts[:: max(1, len(pts) // 8000)]
            ax.scatter(p[:, 0], p[:, 2], s=0.3, c=c, label=name)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, ref camera frame)")
        ax.set_ylabel("z (depth, m)")
        ax.legend(markerscale=15, loc="upper right", fontsize=8)
        ax.set_title(f"{bench}-band pair ({r['ref_id']}, {r['src_id']}), overlap {r['overlap']:.2f}: bird's-eye",
                     fontsize=9)
    ax = fig.add_subplot(2, 3, 6)
    ax.hist([r["overlap"] for r in records], bins=np.asarray(OVERLAP_BINS), color="gray", edgecolor="k")
    ax.set_xlabel("overlap ratio")
    ax.set_title(f"{len(records)} {'test' if test else 'train'} pairs")
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return png

