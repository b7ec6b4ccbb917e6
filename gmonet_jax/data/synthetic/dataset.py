"""Generating the synthetic indoor dataset: per scene (:func:`generate_scene`) a room, its fragments and pairs;
the whole dataset (:func:`generate_dataset`) written in the GeoTransformer 3DMatch layout; the default dataset
in the user cache (:func:`ensure_default_dataset`)."""

from __future__ import annotations

import hashlib
import json
import logging
import pickle
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from gmonet_jax.data.synthetic.cache import cache_base_dir, ensure_dataset, write_directory_atomically
from gmonet_jax.data.synthetic.config import (
    DEFAULT_CONFIG,
    INFO_FILE,
    PICKLE_PROTOCOL,
    SPLIT_DIR,
    SPLITS,
    SYNTHETIC_VERSION,
    SyntheticConfig,
)
from gmonet_jax.data.synthetic.pairs import information_matrix, select_pairs
from gmonet_jax.data.synthetic.path import scan_path
from gmonet_jax.data.synthetic.render import Renderer, camera_trajectory
from gmonet_jax.data.synthetic.scene import LAYOUTS, VARIED_LAYOUTS, build_scene

logger = logging.getLogger(__name__)


def scene_names(cfg: SyntheticConfig) -> dict[str, list[str]]:
    counts = {"train": cfg.train_scenes, "val": cfg.val_scenes, "test": cfg.test_scenes}
    return {s: [f"synth-{s}-{k:03d}" for k in range(counts[s])] for s in SPLITS}


def generate_scene(cfg: SyntheticConfig, split: str, index: int):
    """Scene, fragment poses (F, 4, 4) camera->world, fragments (list of (N, 3) float32) and pair bands."""
    ss = np.random.SeedSequence((cfg.seed, SPLITS.index(split), index))
    scene_rng, traj_rng, render_rng, pair_rng, info_rng = (np.random.default_rng(s) for s in ss.spawn(5))
    # layouts cycle with the scene index, so every split with >= 4 scenes holds all four
    layouts = LAYOUTS if cfg.scene_style == "classic" else VARIED_LAYOUTS
    scene = build_scene(scene_rng, cfg.room_size, cfg.dark_object_prob, layouts[index % len(layouts)],
                        style=cfg.scene_style)
    nf, nk = cfg.fragments_per_scene, cfg.frames_per_fragment
    # frames of fragment k sweep [k, k + fragment_sweep) fragment spacings of the trajectory
    frames = np.arange(nk) * cfg.fragment_sweep
    if cfg.trajectory == "loop":
        fine = camera_trajectory(traj_rng, scene, nf * nk, cfg.loops)  # nk samples per fragment spacing
    else:  # an open path: the last fragment's frames run on past its start instead of wrapping around
        num = (nf - 1) * nk + int(np.round(frames[-1])) + 1
        fine = scan_path(traj_rng, scene, num, nk, cfg.path_step_m, cfg.path_step_deg, cfg.path_clearance)
    renderer = Renderer(scene, cfg)
    fragments, poses = [], []
    for k in range(nf):
        idx = np.round(k * nk + frames).astype(np.int64) % len(fine)
        frag_poses = fine[idx]
        fragments.append(renderer.fragment(frag_poses, render_rng))
        poses.append(frag_poses[0])
    poses = np.stack(poses)
    pairs = select_pairs(fragments, poses, cfg, pair_rng)
    return scene, poses, fragments, pairs, info_rng


def generate_dataset(out: str | Path, cfg: SyntheticConfig = DEFAULT_CONFIG, *, progress: bool = True,
                     replace: bool = False, workers: int = 1) -> Path:
    """Generate the dataset described by ``cfg`` into the new directory ``out`` (atomically) and return it.

    The files are written to a temporary sibling directory that is renamed to ``out`` at the end, so an
    interrupted run never leaves a partial dataset. Raises FileExistsError when ``out`` already exists, unless
    ``replace`` (the old dataset is replaced once the new one is complete). workers > 1: scenes are generated in
    that many processes (the files are the same: every scene draws from its own seed).
    """
    if not isinstance(cfg, SyntheticConfig):
        raise TypeError(f"cfg must be a SyntheticConfig, got {type(cfg).__name__}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"generate_dataset: workers must be an int >= 1, got {workers!r}")
    return write_directory_atomically(out, lambda tmp: _generate_into(tmp, cfg, progress, workers), replace=replace)


def _generated_scenes(cfg: SyntheticConfig, jobs: list[tuple[str, int]], workers: int):
    """:func:`generate_scene` of every (split, index) of ``jobs``, in order: here, or in ``workers`` spawned
    processes with at most 2 scenes per worker waiting to be written."""
    if workers == 1:
        for split, index in jobs:
            yield generate_scene(cfg, split, index)
        return
    import multiprocessing
    from collections import deque
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    pending: deque = deque()
    try:
        for split, index in jobs:
            pending.append(pool.submit(generate_scene, cfg, split, index))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _generate_into(root: Path, cfg: SyntheticConfig, progress: bool, workers: int = 1) -> None:
    names = scene_names(cfg)
    jobs = [(split, index) for split in SPLITS for index in range(len(names[split]))]
    total = len(jobs) * cfg.fragments_per_scene
    meta: dict[str, list] = {"train": [], "val": [], "3DMatch": [], "3DLoMatch": []}
    stats: dict[str, Any] = {"scenes": {}, "pairs": {}}
    bar = tqdm(total=total, desc="synthetic 3DMatch fragments", unit="frag", disable=not progress)
    scenes = _generated_scenes(cfg, jobs, workers)
    try:
        for (split, index), generated in zip(jobs, scenes, strict=True):
            scene_name = names[split][index]
            bar.set_postfix_str(scene_name)
            stats["scenes"][scene_name] = _write_scene(root, cfg, split, scene_name, generated, meta)
            bar.update(cfg.fragments_per_scene)
    finally:
        scenes.close()
        bar.close()
    (root / "metadata").mkdir(parents=True, exist_ok=True)
    for name, records in meta.items():
        with open(root / "metadata" / f"{name}.pkl", "wb") as fh:
            pickle.dump(records, fh, protocol=PICKLE_PROTOCOL)
        stats["pairs"][name] = len(records)
    info = {"generator": "gmonet_jax.data.synthetic", "version": cfg.version, "config": cfg.to_dict(),
            "splits": names, **stats}
    (root / INFO_FILE).write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")


def _write_scene(root: Path, cfg: SyntheticConfig, split: str, scene_name: str, generated,
                 meta: dict[str, list]) -> dict[str, Any]:
    """Write a scene of ``split`` (``generated`` by :func:`generate_scene`): its fragments, ``poses.log`` and
    (test scenes) benchmark files; append its pair records to ``meta``; returns the scene's entry of the info
    file."""
    scene, poses, fragments, pairs, info_rng = generated
    folder = root / "data" / SPLIT_DIR[split] / scene_name
    folder.mkdir(parents=True, exist_ok=True)
    for k, frag in enumerate(fragments):
        np.save(folder / f"cloud_bin_{k}.npy", np.ascontiguousarray(frag, np.float32))
    _write_poses(folder / "poses.log", poses)
    if split == "test":
        for band, bench in (("high", "3DMatch"), ("low", "3DLoMatch")):
            meta[bench] += [_pair_record(split, scene_name, *p) for p in pairs[band]]
            _write_gt(root / "metadata" / "benchmarks" / bench / scene_name, pairs[band], fragments,
                      cfg.fragments_per_scene, info_rng, cfg.overlap_radius)
    else:
        both = sorted(pairs["high"] + pairs["low"], key=lambda e: (e[0], e[1]))
        meta[split] += [_pair_record(split, scene_name, *p) for p in both]
    return {"split": split, "layout": scene.layout, "size": [round(float(s), 4) for s in scene.size],
            "points": [int(len(f)) for f in fragments], "high_pairs": len(pairs["high"]),
            "low_pairs": len(pairs["low"])}


def _fmt_row(values) -> str:
    return "\t ".join(f"{float(v): .8e}" for v in values) + "\t\n"


def _write_gt(folder: Path, pairs, fragments, num_frags: int, rng: np.random.Generator, radius: float):
    folder.mkdir(parents=True, exist_ok=True)
    log, info, ovl = [], [], []
    for i, j, ov, t in pairs:
        head = f"{i}\t {j}\t {num_frags}\t\n"
        t = t.copy()
        t[3] = [0.0, 0.0, 0.0, 1.0]
        log.append(head + "".join(_fmt_row(r) for r in t))
        m = information_matrix(fragments[j], fragments[i], t, radius, rng)
        info.append(head + "".join(_fmt_row(r) for r in m))
        ovl.append(f"{i},{j},{ov:.4f}\n")
    (folder / "gt.log").write_text("".join(log))
    (folder / "gt.info").write_text("".join(info))
    (folder / "gt_overlap.log").write_text("".join(ovl))


def _pair_record(split: str, scene: str, i: int, j: int, ov: float, t: np.ndarray) -> dict[str, Any]:
    d = SPLIT_DIR[split]
    rec = {"frag_id0": int(i), "frag_id1": int(j), "overlap": float(ov),
           "pcd0": f"{d}/{scene}/cloud_bin_{i}.npy", "pcd1": f"{d}/{scene}/cloud_bin_{j}.npy",
           "rotation": np.ascontiguousarray(t[:3, :3], np.float64),
           "translation": np.ascontiguousarray(t[:3, 3], np.float64), "scene_name": scene}
    return dict(sorted(rec.items()))



def _write_poses(path: Path, poses: np.ndarray):
    """poses.log of a generated scene: per fragment a line ``k`` and its 4x4 camera-to-world pose."""
    path.write_text("".join(f"{k}\n" + "".join(_fmt_row(r) for r in p) for k, p in enumerate(poses)))


def read_poses(path: Path) -> np.ndarray:
    """(F, 4, 4) camera-to-world poses of a scene's ``poses.log`` (see :func:`_write_poses`)."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 5:
        raise ValueError(f"{path}: expected blocks of 5 lines (index, 4x4 pose), got {len(lines)} lines")
    return np.array([[[float(v) for v in lines[b + 1 + r]] for r in range(4)] for b in range(0, len(lines), 5)])


def default_cache_dir(seed: int = 0, config: SyntheticConfig | None = None) -> Path:
    """``$GMONET_CACHE/synthetic3dmatch-v1-seed<seed>`` (default base: ``~/.cache/gmonet_jax``) for the default
    settings; for any other ``config`` ``synthetic3dmatch-<version>-<hash of its settings but the seed>-seed<seed>``,
    so a dataset of other settings is never taken for the default one (nor for one of a third setting)."""
    if config is None or config.replace(seed=0) == DEFAULT_CONFIG.replace(seed=0):
        return cache_base_dir() / f"synthetic3dmatch-{SYNTHETIC_VERSION}-seed{seed}"
    text = json.dumps(config.replace(seed=0).to_dict(), sort_keys=True)
    digest = hashlib.sha256(text.encode()).hexdigest()[:10]
    return cache_base_dir() / f"synthetic3dmatch-{config.version}-{digest}-seed{seed}"


def is_complete(root: str | Path) -> bool:
    """True when ``root`` holds a finished synthetic dataset (its info file is written last)."""
    root = Path(root)
    return (root / INFO_FILE).is_file() and (root / "metadata" / "train.pkl").is_file()


def ensure_default_dataset(root: Path | None = None, *, seed: int = 0, progress: bool = True,
                           config: SyntheticConfig | None = None, workers: int = 1) -> Path:
    """Return the root of the default synthetic dataset, generating it first when it is absent.

    root: where the dataset lives (default :func:`default_cache_dir` of ``config``: a folder of its own for
    settings other than the default). A directory that exists but is not a finished synthetic dataset raises
    FileExistsError instead of being overwritten. config: what to generate (default ``DEFAULT_CONFIG``; its seed
    is replaced by ``seed``). An existing complete dataset is reused as is.
    """
    root = default_cache_dir(seed, config) if root is None else Path(root)

    def generate() -> Path:
        cfg = (DEFAULT_CONFIG if config is None else config).replace(seed=seed)
        logger.warning(f"generating the synthetic 3DMatch-layout dataset ({_size(cfg)}) into {root}; this runs "
                       "once and is reused afterwards")
        return generate_dataset(root, cfg, progress=progress, workers=workers)

    return ensure_dataset(root, is_complete, generate, "synthetic dataset", INFO_FILE)


def _size(cfg: SyntheticConfig) -> str:
    scenes = cfg.train_scenes + cfg.val_scenes + cfg.test_scenes
    return (f"{cfg.train_scenes}/{cfg.val_scenes}/{cfg.test_scenes} train/val/test scenes, "
            f"{scenes * cfg.fragments_per_scene} fragments")
