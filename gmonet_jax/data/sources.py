"""Pair sources: random-access sequences of :class:`~gmonet_jax.data.batch.PairSample`.

Every source has ``len(source)`` and ``source[i] -> PairSample`` (so a parallel loader can fetch any index in
any worker) and ``source.describe(i)`` (metadata only, no file I/O). Sources:

* :class:`NpzPairSource` - the ``<scene>__<ref_id>__<src_id>.npz`` pair files of ``shared/data/SOURCES.md``.
* :class:`ThreeDMatchSource` - 3DMatch / 3DLoMatch with GeoTransformer (list of dicts) or Predator (dict of
  lists) metadata pickles; fragments ``.pth`` (legacy torch pickles, read without torch), ``.npy`` or ``.ply``.
* :class:`KittiSource` - KITTI odometry, raw (velodyne ``.bin`` + poses + calib, standard >= 10 m pairing) or the
  GeoTransformer downsampled ``.npy`` + metadata pickle layout.

Benchmark metadata readers: :func:`read_gt_log`, :func:`read_gt_info`, :func:`read_gt_overlap`,
:func:`read_benchmark_scene`.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gmonet_jax.data.batch import PairSample
from gmonet_jax.data.io import check_points, load_pickle, load_points
from gmonet_jax.errors import InputError
from gmonet_jax.geometry import check_rigid, inverse_transform, make_transform

BENCHMARKS = ("3DMatch", "3DLoMatch")

THREEDMATCH_LAYOUT = """\
expected 3DMatch layout (GeoTransformer's, data from https://github.com/qinzheng93/GeoTransformer -
'3DMatch' download, the Predator/GeoTransformer 2.5 cm fragments):
  <root>/data/train/<scene>/cloud_bin_<N>.pth     (also .npy / .ply)
  <root>/data/test/<scene>/cloud_bin_<N>.pth
  <root>/metadata/{train,val,3DMatch,3DLoMatch}.pkl   GeoTransformer list-of-dicts layout, or
  <root>/metadata/{train_info,val_info,3DMatch,3DLoMatch}.pkl   Predator dict-of-lists layout
  <root>/metadata/benchmarks/{3DMatch,3DLoMatch}/<scene>/{gt.log,gt.info,gt_overlap.log}   (optional)"""

KITTI_LAYOUT = """\
expected KITTI odometry layout (http://www.cvlibs.net/datasets/kitti/eval_odometry.php: velodyne laser data,
calibration files, ground-truth poses):
  raw:         <root>/sequences/<NN>/velodyne/<FFFFFF>.bin, <root>/sequences/<NN>/calib.txt,
               <root>/poses/<NN>.txt   (or <root>/sequences/<NN>/poses.txt)
  downsampled: <root>/downsampled/<NN>/<FFFFFF>.npy + <root>/metadata/{train,val,test}.pkl (GeoTransformer)"""

KITTI_SPLITS = {"train": (0, 1, 2, 3, 4, 5), "val": (6, 7), "test": (8, 9, 10)}


# ----------------------------------------------------------------------------------------------------------
# benchmark metadata (gt.log / gt.info / gt_overlap.log)


def _read_numbers(path: Path) -> list[list[str]]:
    if not path.is_file():
        raise FileNotFoundError(f"benchmark file not found: {path}")
    return [ln.replace(",", " ").split() for ln in path.read_text().splitlines() if ln.strip()]


def _read_blocks(path: Path, rows: int, cols: int) -> tuple[dict[tuple[int, int], np.ndarray], int]:
    lines = _read_numbers(path)
    if len(lines) % (rows + 1):
        raise InputError(f"{path}: {len(lines)} non-empty lines is not a multiple of {rows + 1} "
                         f"(a header 'i j n' and a {rows}x{cols} matrix per pair)")
    out: dict[tuple[int, int], np.ndarray] = {}
    num_fragments = 0
    for b in range(0, len(lines), rows + 1):
        head = lines[b]
        try:
            i, j, n = int(head[0]), int(head[1]), int(head[2])
            mat = np.array([[float(v) for v in lines[b + 1 + r][:cols]] for r in range(rows)])
        except (ValueError, IndexError):
            raise InputError(f"{path}: malformed block at non-empty line {b + 1}: {head}") from None
        if mat.shape != (rows, cols):
            raise InputError(f"{path}: block for pair ({i}, {j}) is not {rows}x{cols}")
        out[(i, j)] = mat
        num_fragments = n
    return out, num_fragments


def read_gt_log(path: str | Path) -> tuple[dict[tuple[int, int], np.ndarray], int]:
    """gt.log -> ({(i, j): (4, 4) float64 transform mapping fragment j (src) into fragment i (ref)}, n_fragments)."""
    return _read_blocks(Path(path), 4, 4)


def read_gt_info(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """gt.info -> {(i, j): (6, 6) float64 information matrix} (the RR criterion of reference-notes sec. 3)."""
    return _read_blocks(Path(path), 6, 6)[0]


def read_gt_overlap(path: str | Path) -> dict[tuple[int, int], float]:
    """gt_overlap.log (lines ``i,j,overlap``) -> {(i, j): overlap}."""
    out = {}
    path = Path(path)
    for k, row in enumerate(_read_numbers(path)):
        try:
            out[(int(row[0]), int(row[1]))] = float(row[2])
        except (ValueError, IndexError):
            raise InputError(f"{path}: malformed line {k + 1}: {row} (expected 'i,j,overlap')") from None
    return out


@dataclass(frozen=True)
class BenchmarkScene:
    """One scene of a 3DMatch/3DLoMatch benchmark: pairs in gt.log order (ref_id i, src_id j)."""

    benchmark: str
    scene: str
    num_fragments: int
    pairs: tuple[tuple[int, int], ...]
    transforms: dict[tuple[int, int], np.ndarray] = field(repr=False)
    infos: dict[tuple[int, int], np.ndarray] = field(repr=False)
    overlaps: dict[tuple[int, int], float] = field(repr=False)

    def non_consecutive(self) -> tuple[tuple[int, int], ...]:
        """Pairs with j > i + 1 (the ones Registration Recall is computed on)."""
        return tuple(p for p in self.pairs if p[1] > p[0] + 1)


def read_benchmark_scene(scene_dir: str | Path) -> BenchmarkScene:
    """Read ``<benchmarks>/<benchmark>/<scene>/{gt.log, gt.info, gt_overlap.log}`` (overlap optional)."""
    scene_dir = Path(scene_dir)
    transforms, n = read_gt_log(scene_dir / "gt.log")
    infos = read_gt_info(scene_dir / "gt.info") if (scene_dir / "gt.info").is_file() else {}
    ov_path = scene_dir / "gt_overlap.log"
    overlaps = read_gt_overlap(ov_path) if ov_path.is_file() else {}
    return BenchmarkScene(scene_dir.parent.name, scene_dir.name, n, tuple(transforms), transforms, infos, overlaps)


def read_benchmark(benchmarks_dir: str | Path, benchmark: str) -> dict[str, BenchmarkScene]:
    """All scenes of one benchmark: ``benchmarks_dir/<benchmark>/<scene>/`` -> {scene: BenchmarkScene}."""
    if benchmark not in BENCHMARKS:
        raise InputError(f"unknown benchmark {benchmark!r}; choose one of {BENCHMARKS}")
    root = Path(benchmarks_dir) / benchmark
    if not root.is_dir():
        raise FileNotFoundError(f"benchmark folder not found: {root}\n{THREEDMATCH_LAYOUT}")
    return {d.name: read_benchmark_scene(d) for d in sorted(root.iterdir()) if (d / "gt.log").is_file()}


# ----------------------------------------------------------------------------------------------------------
# shared helpers


def _sample(src, ref, transform, name: str, **meta) -> PairSample:
    src = check_points(src, name=f"{name} (src)")
    ref = check_points(ref, name=f"{name} (ref)")
    t = check_rigid(transform, name=f"{name} (transform)")
    base = {"scene": "", "src_id": -1, "ref_id": -1, "overlap": float("nan"), "benchmark": "", "index": -1}
    base.update(meta)
    return PairSample(src=src, ref=ref, transform=t, meta=base)


@functools.lru_cache(maxsize=64)
def _cached_points(path: str) -> np.ndarray:
    """Fragments are shared by many pairs: keep a small per-process cache (read-only arrays)."""
    pts = load_points(path)
    pts.setflags(write=False)
    return pts


# ----------------------------------------------------------------------------------------------------------
# npz pair files


_NPZ_NAME = re.compile(r"^(?P<scene>.+)__(?P<ref>\d+)__(?P<src>\d+)\.npz$")


class NpzPairSource:
    """Pair files ``<scene>__<ref_id>__<src_id>.npz`` (keys src, ref, transform [src->ref], overlap, ...).

    root: a folder of such files (sorted by name) or an explicit sequence of paths. ``benchmark`` keeps only
    pairs whose ``benchmark`` field contains it ("3DMatch" / "3DLoMatch"; "3DMatch+3DLoMatch" counts for both).
    Never uses ``allow_pickle``.
    """

    def __init__(self, root: str | Path | Sequence[str | Path], benchmark: str | None = None):
        if isinstance(root, str | Path):
            root = Path(root)
            if not root.is_dir():
                raise FileNotFoundError(
                    f"npz pair folder not found: {root} (expected files <scene>__<ref_id>__<src_id>.npz, "
                    "see shared/data/SOURCES.md)")
            files = sorted(root.glob("*.npz"))
            if not files:
                raise FileNotFoundError(f"no <scene>__<ref_id>__<src_id>.npz files in {root}")
        else:
            files = [Path(f) for f in root]
        if benchmark is not None and benchmark not in BENCHMARKS:
            raise InputError(f"unknown benchmark {benchmark!r}; choose one of {BENCHMARKS} or None")
        self.files: list[Path] = []
        self._meta: list[dict[str, Any]] = []
        for f in files:
            m = _NPZ_NAME.match(f.name)
            if m is None:
                raise InputError(f"{f}: pair file name must be <scene>__<ref_id>__<src_id>.npz")
            meta = {"scene": m["scene"], "ref_id": int(m["ref"]), "src_id": int(m["src"]), "path": str(f)}
            if benchmark is not None:
                with self._open(f) as z:
                    bm = str(z["benchmark"]) if "benchmark" in z.files else ""
                if benchmark not in bm.split("+"):
                    continue
            self.files.append(f)
            self._meta.append(meta)
        self.benchmark = benchmark

    @staticmethod
    def _open(path: Path):
        if not path.is_file():
            raise FileNotFoundError(f"pair file not found: {path}")
        try:
            return np.load(path, allow_pickle=False)
        except Exception as e:
            raise InputError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None

    def __len__(self) -> int:
        return len(self.files)

    def describe(self, index: int) -> dict[str, Any]:
        return dict(self._meta[index], index=index)

    def __getitem__(self, index: int) -> PairSample:
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range [0, {len(self)})")
        path = self.files[index]
        with self._open(path) as z:
            missing = {"src", "ref", "transform"} - set(z.files)
            if missing:
                raise InputError(f"{path}: missing keys {sorted(missing)} (have {sorted(z.files)})")
            try:
                src, ref, t = z["src"], z["ref"], z["transform"]
                extra = {k: z[k].item() for k in ("overlap", "overlap_benchmark", "benchmark") if k in z.files}
            except Exception as e:
                raise InputError(f"{path}: corrupt array data ({type(e).__name__}: {e})") from None
        meta = self.describe(index)
        meta.update({k: (float(v) if k.startswith("overlap") else str(v)) for k, v in extra.items()})
        return _sample(src, ref, t, str(path), **meta)


# ----------------------------------------------------------------------------------------------------------
# 3DMatch / 3DLoMatch


_FRAG = re.compile(r"cloud_bin_(\d+)")


def parse_3dmatch_metadata(obj: Any, source: str = "<metadata>") -> list[dict[str, Any]]:
    """Normalise both public metadata layouts to a list of records.

    GeoTransformer: list of dicts {scene_name, frag_id0 (ref), frag_id1 (src), pcd0, pcd1, rotation, translation,
    overlap}; Predator: dict of lists {src, tgt (ref), rot, trans (3, 1), overlap}. In both, ref = R src + t.
    Returns [{scene, ref_id, src_id, ref_path, src_path, transform (4, 4), overlap}].
    """
    records = []
    if isinstance(obj, list):
        for k, d in enumerate(obj):
            try:
                records.append({
                    "scene": str(d["scene_name"]), "ref_id": int(d["frag_id0"]), "src_id": int(d["frag_id1"]),
                    "ref_path": str(d["pcd0"]), "src_path": str(d["pcd1"]),
                    "transform": make_transform(np.asarray(d["rotation"], np.float64),
                                                np.asarray(d["translation"], np.float64)),
                    "overlap": float(d.get("overlap", np.nan)),
                })
            except (KeyError, TypeError, ValueError) as e:
                raise InputError(f"{source}: entry {k} is not a GeoTransformer metadata record ({e!r})") from None
    elif isinstance(obj, dict):
        need = {"src", "tgt", "rot", "trans"}
        if not need <= set(obj):
            raise InputError(f"{source}: Predator metadata needs keys {sorted(need)}, has {sorted(obj)}")
        n = len(obj["src"])
        overlaps = obj.get("overlap", [np.nan] * n)
        for k in range(n):
            src_path, ref_path = str(obj["src"][k]), str(obj["tgt"][k])
            ms, mr = _FRAG.search(src_path), _FRAG.search(ref_path)
            if ms is None or mr is None:
                raise InputError(f"{source}: entry {k} paths {src_path!r}/{ref_path!r} lack cloud_bin_<N>")
            records.append({
                "scene": Path(ref_path).parent.name, "ref_id": int(mr.group(1)), "src_id": int(ms.group(1)),
                "ref_path": ref_path, "src_path": src_path,
                "transform": make_transform(np.asarray(obj["rot"][k], np.float64),
                                            np.asarray(obj["trans"][k], np.float64).reshape(3)),
                "overlap": float(overlaps[k]),
            })
    else:
        raise InputError(f"{source}: expected a list of dicts (GeoTransformer) or a dict of lists (Predator), "
                         f"got {type(obj).__name__}")
    return records


def load_3dmatch_metadata(path: str | Path) -> list[dict[str, Any]]:
    """Read a metadata pickle of either layout with the restricted unpickler; see :func:`parse_3dmatch_metadata`."""
    return parse_3dmatch_metadata(load_pickle(path), source=str(path))


_3DMATCH_META_NAMES = {
    "train": ("train.pkl", "train_info.pkl"),
    "val": ("val.pkl", "val_info.pkl"),
    "3DMatch": ("3DMatch.pkl",),
    "3DLoMatch": ("3DLoMatch.pkl",),
}


class ThreeDMatchSource:
    """3DMatch / 3DLoMatch pairs from a data root (layout in :data:`THREEDMATCH_LAYOUT`).

    split: "train", "val", "test" (the benchmark named by ``benchmark``), or "3DMatch" / "3DLoMatch".
    metadata: an explicit metadata pickle (either layout) instead of ``<root>/metadata/<split>.pkl``.
    min_overlap: drop pairs with a metadata overlap below it (None: keep all).
    Fragment paths in the metadata are relative to ``<root>/data``; a missing ``.pth`` falls back to the same
    stem with ``.npy`` then ``.ply``.
    """

    def __init__(self, root: str | Path, split: str = "train", benchmark: str = "3DMatch",
                 metadata: str | Path | None = None, min_overlap: float | None = None):
        valid = ("train", "val", "test", *BENCHMARKS)
        if split not in valid:
            raise InputError(f"unknown 3DMatch split {split!r}; choose one of {valid}")
        if benchmark not in BENCHMARKS:
            raise InputError(f"unknown benchmark {benchmark!r}; choose one of {BENCHMARKS}")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"3DMatch root not found: {self.root}\n{THREEDMATCH_LAYOUT}")
        key = benchmark if split == "test" else split
        if metadata is None:
            cands = [self.root / "metadata" / n for n in _3DMATCH_META_NAMES[key]]
            found = [c for c in cands if c.is_file()]
            if not found:
                raise FileNotFoundError(
                    f"3DMatch metadata for split {split!r} not found (looked for {[str(c) for c in cands]})\n"
                    f"{THREEDMATCH_LAYOUT}")
            metadata = found[0]
        self.metadata_path = Path(metadata)
        records = load_3dmatch_metadata(self.metadata_path)
        if min_overlap is not None:
            records = [r for r in records if not r["overlap"] < min_overlap]
        self.records = records
        self.split = split
        self.benchmark = key if key in BENCHMARKS else ""

    def __len__(self) -> int:
        return len(self.records)

    def fragment_path(self, rel: str) -> Path:
        p = self.root / "data" / rel
        if p.is_file():
            return p
        for suffix in (".npy", ".ply"):
            alt = p.with_suffix(suffix)
            if alt.is_file():
                return alt
        raise FileNotFoundError(f"3DMatch fragment not found: {p} (also tried .npy/.ply)\n{THREEDMATCH_LAYOUT}")

    def describe(self, index: int) -> dict[str, Any]:
        r = self.records[index]
        return {"scene": r["scene"], "ref_id": r["ref_id"], "src_id": r["src_id"], "overlap": r["overlap"],
                "benchmark": self.benchmark, "index": index}

    def __getitem__(self, index: int) -> PairSample:
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range [0, {len(self)})")
        r = self.records[index]
        src_path, ref_path = self.fragment_path(r["src_path"]), self.fragment_path(r["ref_path"])
        src, ref = _cached_points(str(src_path)), _cached_points(str(ref_path))
        return _sample(src, ref, r["transform"], f"{self.metadata_path}[{index}]", **self.describe(index))


# ----------------------------------------------------------------------------------------------------------
# KITTI odometry


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI poses file (one 3x4 row-major cam0 pose per line; an optional leading timestamp column is dropped).

    Returns (F, 4, 4) float64.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI poses file not found: {path}\n{KITTI_LAYOUT}")
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        vals = np.array([[float(v) for v in r[-12:]] for r in rows if len(r) in (12, 13)])
    except ValueError:
        raise InputError(f"{path}: non-numeric pose values") from None
    if len(vals) != len(rows) or len(vals) == 0:
        raise InputError(f"{path}: every line must hold 12 pose values (3x4 row-major)")
    poses = np.tile(np.eye(4), (len(vals), 1, 1))
    poses[:, :3, :4] = vals.reshape(-1, 3, 4)
    return poses


def read_kitti_calib(path: str | Path) -> np.ndarray:
    """``Tr`` (velodyne -> cam0) from a KITTI odometry calib.txt, as (4, 4) float64."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI calib file not found: {path}\n{KITTI_LAYOUT}")
    for ln in path.read_text().splitlines():
        if ln.startswith("Tr:") or ln.startswith("Tr_velo_to_cam:"):
            vals = [float(v) for v in ln.split(":", 1)[1].split()]
            if len(vals) != 12:
                raise InputError(f"{path}: Tr line has {len(vals)} values, expected 12")
            tr = np.eye(4)
            tr[:3] = np.reshape(vals, (3, 4))
            return tr
    raise InputError(f"{path}: no 'Tr:' (velodyne -> cam0) line")


def kitti_relative_transform(pose_src: np.ndarray, pose_ref: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Velodyne-frame src -> ref transform: inv(P_ref Tr) (P_src Tr). Poses are cam0 -> world, Tr velo -> cam0."""
    return inverse_transform(pose_ref @ tr) @ (pose_src @ tr)


def kitti_standard_pairs(poses: np.ndarray, min_distance: float = 10.0, window: int = 100) -> list[tuple[int, int]]:
    """Standard KITTI pairing (Predator / GeoTransformer / FCGF): walk the sequence, pair the current frame with
    the frame just before the first one (within ``window`` frames) at least ``min_distance`` m away, then
    continue after the partner. Returns [(src_frame, ref_frame)] with ref later than src.

    poses: (F, 4, 4) cam0 poses; distances between cam0 positions.
    """
    pos = poses[:, :3, 3]
    n = len(pos)
    pairs = []
    cur = 0
    while cur < n:
        d = np.linalg.norm(pos[cur:cur + window] - pos[cur], axis=1)
        far = np.flatnonzero(d > min_distance)
        if len(far) == 0:
            cur += 1
            continue
        nxt = cur + int(far[0]) - 1
        if nxt >= n:
            break
        pairs.append((int(cur), int(nxt)))
        cur = nxt + 1
    return pairs


class KittiSource:
    """KITTI odometry pairs (layouts in :data:`KITTI_LAYOUT`).

    layout "raw": velodyne ``.bin`` + poses + calib; pairs from :func:`kitti_standard_pairs` and transforms from
      the GT poses (no ICP refinement); scans are grid-subsampled at ``voxel_size`` (barycenters) on load.
    layout "downsampled": GeoTransformer's ``downsampled/<NN>/<FFFFFF>.npy`` + ``metadata/<split>.pkl``
      (list of dicts {seq_id, frame0 (ref), frame1 (src), transform (src -> ref, ICP-refined), pcd0, pcd1}).
    split: "train" (00-05), "val" (06-07), "test" (08-10); ``sequences`` overrides the split's sequences (raw).
    """

    def __init__(self, root: str | Path, split: str = "train", layout: str = "downsampled",
                 voxel_size: float | None = 0.3, sequences: Sequence[int] | None = None,
                 min_distance: float = 10.0):
        if split not in KITTI_SPLITS:
            raise InputError(f"unknown KITTI split {split!r}; choose one of {tuple(KITTI_SPLITS)}")
        if layout not in ("raw", "downsampled"):
            raise InputError(f"unknown KITTI layout {layout!r}; choose 'raw' or 'downsampled'")
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI root not found: {self.root}\n{KITTI_LAYOUT}")
        self.split, self.layout, self.voxel_size = split, layout, voxel_size
        self.records: list[dict[str, Any]] = []
        if layout == "downsampled":
            meta_path = self.root / "metadata" / f"{split}.pkl"
            if not meta_path.is_file():
                raise FileNotFoundError(f"KITTI metadata not found: {meta_path}\n{KITTI_LAYOUT}")
            meta = load_pickle(meta_path)
            if not isinstance(meta, list):
                raise InputError(f"{meta_path}: expected a list of dicts (GeoTransformer KITTI metadata)")
            for k, d in enumerate(meta):
                try:
                    self.records.append({
                        "seq": int(d["seq_id"]), "ref_id": int(d["frame0"]), "src_id": int(d["frame1"]),
                        "ref_path": self.root / str(d["pcd0"]), "src_path": self.root / str(d["pcd1"]),
                        "transform": np.asarray(d["transform"], np.float64)})
                except (KeyError, TypeError, ValueError) as e:
                    raise InputError(f"{meta_path}: entry {k} is not a KITTI metadata record ({e!r})") from None
        else:
            for seq in sequences if sequences is not None else KITTI_SPLITS[split]:
                seq_dir = self.root / "sequences" / f"{seq:02d}"
                poses_path = self.root / "poses" / f"{seq:02d}.txt"
                if not poses_path.is_file():
                    poses_path = seq_dir / "poses.txt"
                poses = read_kitti_poses(poses_path)
                tr = read_kitti_calib(seq_dir / "calib.txt")
                for s, r in kitti_standard_pairs(poses, min_distance):
                    self.records.append({
                        "seq": seq, "ref_id": r, "src_id": s,
                        "ref_path": seq_dir / "velodyne" / f"{r:06d}.bin",
                        "src_path": seq_dir / "velodyne" / f"{s:06d}.bin",
                        "transform": kitti_relative_transform(poses[s], poses[r], tr)})

    def __len__(self) -> int:
        return len(self.records)

    def describe(self, index: int) -> dict[str, Any]:
        r = self.records[index]
        return {"scene": f"{r['seq']:02d}", "ref_id": r["ref_id"], "src_id": r["src_id"],
                "overlap": float("nan"), "benchmark": "KITTI", "index": index}

    def _load(self, path: Path) -> np.ndarray:
        pts = _cached_points(str(path))
        if self.layout == "raw" and self.voxel_size:
            from gmonet_jax.data.pyramid import grid_subsample

            pts = grid_subsample(pts, self.voxel_size)
        return pts

    def __getitem__(self, index: int) -> PairSample:
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range [0, {len(self)})")
        r = self.records[index]
        return _sample(self._load(r["src_path"]), self._load(r["ref_path"]), r["transform"],
                       f"KITTI {r['seq']:02d} {r['src_id']}->{r['ref_id']}", **self.describe(index))


class ListSource:
    """A source over in-memory samples (tests, demos); meta index is filled in."""

    def __init__(self, samples: Sequence[PairSample]):
        self.samples = list(samples)

    def __len__(self) -> int:
        return len(self.samples)

    def describe(self, index: int) -> Mapping[str, Any]:
        return dict(self.samples[index].meta, index=index)

    def __getitem__(self, index: int) -> PairSample:
        s = self.samples[index]
        return s._replace(meta=dict(s.meta, index=index))



class SubsetSource:
    """A lazy view of ``indices`` of another source (``len``, ``[i]``, ``describe``). Samples keep the parent's
    ``meta["index"]``, so their per-pair randomness is the same as in the full source."""

    def __init__(self, source, indices):
        self.source, self.indices = source, [int(i) for i in indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> PairSample:
        if not 0 <= i < len(self.indices):
            raise IndexError(f"pair index {i} out of range [0, {len(self.indices)})")
        return self.source[self.indices[i]]

    def describe(self, i: int) -> Mapping[str, Any]:
        return self.source.describe(self.indices[i])


class RotatedSource:
    """Another source with a random rotation added to every source cloud ("rotated 3DMatch"): pair ``i``'s
    source is turned about its own centroid by a rotation drawn uniformly from SO(3) (angle at most ``max_deg``
    about a uniform axis when ``max_deg`` < 180) from ``(seed, i)``, and its ground truth is updated to match, so
    the same seed gives the same rotations. A method that looks good only because the test fragments are already
    nearly aligned does not look good here."""

    def __init__(self, source, seed: int = 0, max_deg: float = 180.0):
        if not 0 < max_deg <= 180:
            raise ValueError(f"RotatedSource: max_deg must be in (0, 180], got {max_deg}")
        self.source, self.seed, self.max_deg = source, int(seed), float(max_deg)

    def __len__(self) -> int:
        return len(self.source)

    def describe(self, i: int) -> Mapping[str, Any]:
        return dict(self.source.describe(i), rotation_seed=self.seed)

    def rotation(self, i: int) -> np.ndarray:
        """(3, 3) the rotation added to pair ``i``'s source."""
        from scipy.spatial.transform import Rotation

        rng = np.random.default_rng([self.seed, int(i)])
        if self.max_deg >= 180:
            return Rotation.random(random_state=rng).as_matrix()
        axis = rng.normal(size=3)
        angle = np.deg2rad(rng.uniform(0.0, self.max_deg))
        return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()

    def __getitem__(self, i: int) -> PairSample:
        s, _ = turn_source(self.source[i], self.rotation(i))
        return s._replace(meta=dict(s.meta, rotation_seed=self.seed))


def turn_source(sample: PairSample, rotation: np.ndarray) -> tuple[PairSample, np.ndarray]:
    """``sample`` with its source turned by the (3, 3) ``rotation`` about the source's centroid and the ground
    truth updated to match; with the (4, 4) turn (x -> R (x - c) + c) that maps the old source onto the new."""
    r = np.asarray(rotation, np.float64)
    c = np.asarray(sample.src, np.float64).mean(0)
    turn = np.eye(4)
    turn[:3, :3], turn[:3, 3] = r, c - r @ c
    src = ((np.asarray(sample.src, np.float64) - c) @ r.T + c).astype(sample.src.dtype)
    transform = np.asarray(sample.transform, np.float64) @ np.linalg.inv(turn)
    return sample._replace(src=src, transform=transform), turn


def spread_subset(source, n: int):
    """``n`` pairs evenly spread over ``source`` (all of it when n <= 0 or n >= len)."""
    if n <= 0 or n >= len(source):
        return source
    return SubsetSource(source, np.unique(np.linspace(0, len(source) - 1, n).round().astype(int)))
