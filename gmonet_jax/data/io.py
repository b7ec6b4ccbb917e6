"""Safe file readers for point clouds and metadata (host, numpy).

Pickles (``.pth`` fragments, ``.pkl`` metadata) can execute code when loaded, so they are read with
:class:`RestrictedUnpickler`, which admits only numpy arrays / dtypes / scalars and the plain containers
the pickle protocol builds itself (list, dict, tuple, str, numbers). ``.npy``/``.npz`` are never loaded with
``allow_pickle=True``.
"""

from __future__ import annotations

import io
import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from gmonet_jax.errors import InputError, UnsafePickleError, require_file

# (module, name) pairs a metadata pickle or a legacy torch.save of numpy arrays may reference.
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("collections", "OrderedDict"),
    # protocol-2 pickles written by Python 3 encode bytes as _codecs.encode(str, "latin1") (torch.save does)
    ("_codecs", "encode"),
}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only numpy array/dtype/scalar constructors (and ``OrderedDict``).

    Anything else (``os.system``, ``builtins.eval``, torch storages, ...) raises :class:`UnsafePickleError`
    naming the offending global and the file.
    """

    def __init__(self, file, source: str = "<pickle>"):
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str):  # noqa: D401 - pickle API
        if (module, name) in _ALLOWED_GLOBALS:
            if module.startswith("numpy._core") or module.startswith("numpy.core"):
                import numpy._core.multiarray as ma  # numpy >= 2
                import numpy._core.numeric as nu

                return getattr(ma if module.endswith("multiarray") else nu, name)
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: refusing to load global '{module}.{name}' - only numpy arrays, scalars and "
            "plain containers are allowed in point-cloud / metadata pickles"
        )

    def persistent_load(self, pid):
        raise UnsafePickleError(
            f"{self._source}: pickle uses persistent ids ({pid!r}), i.e. torch tensors/storages; only legacy "
            "torch.save files of numpy arrays are supported (convert tensors with .numpy() first)"
        )


def restricted_load(path: str | Path, *, max_objects: int = 1) -> list[Any]:
    """Load up to ``max_objects`` consecutive pickles from ``path`` with :class:`RestrictedUnpickler`.

    Returns the list of objects read (stops at end of file). Raises FileNotFoundError / ValueError naming the
    file on missing or corrupt input, :class:`UnsafePickleError` on forbidden content.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pickle file not found: {path}")
    data = path.read_bytes()
    buf = io.BytesIO(data)
    out: list[Any] = []
    for _ in range(max_objects):
        if buf.tell() >= len(data):
            break
        try:
            out.append(RestrictedUnpickler(buf, source=str(path)).load())
        except UnsafePickleError:
            raise
        except Exception as e:  # truncated / corrupt
            raise InputError(f"{path}: corrupt or unreadable pickle ({type(e).__name__}: {e})") from None
    if not out:
        raise InputError(f"{path}: empty pickle file")
    return out


def load_pickle(path: str | Path) -> Any:
    """One restricted pickle object (metadata ``.pkl``)."""
    return restricted_load(path, max_objects=1)[0]


def load_pth(path: str | Path) -> np.ndarray:
    """A legacy (non-zip) ``torch.save`` file holding a numpy array, read without torch.

    The legacy format is a sequence of pickles: magic number, protocol version, system info, then the object
    (followed by a storage-key list, empty when no tensors are stored). The array is the 4th object (or the
    last array found when fewer objects are present).
    """
    path = Path(path)
    if path.is_file() and path.read_bytes()[:2] == b"PK":
        raise InputError(
            f"{path}: zip-format torch file (torch >= 1.6 default); only legacy torch.save pickles of numpy "
            "arrays can be read without torch - re-save with _use_new_zipfile_serialization=False or as .npy"
        )
    objs = restricted_load(path, max_objects=4)
    arrays = [o for o in objs if isinstance(o, np.ndarray)]
    if not arrays:
        raise InputError(f"{path}: no numpy array found in the torch pickle (objects: "
                         f"{[type(o).__name__ for o in objs]})")
    return arrays[-1]


def load_kitti_bin(path: str | Path) -> np.ndarray:
    """KITTI velodyne scan: float32 (x, y, z, intensity) records -> (N, 3) float32 xyz."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI velodyne file not found: {path}")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0 or raw.size % 4:
        raise InputError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16 (x, y, z, intensity float32)")
    return raw.reshape(-1, 4)[:, :3].copy()


POINT_FILE_TYPES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts", ".npy", ".bin", ".pth", ".las", ".laz")
_OPEN3D_TYPES = (".ply", ".pcd", ".xyzn", ".xyzrgb", ".pts")


def load_las(path: Path) -> np.ndarray:
    """LAS / LAZ points (float64, scaled and offset) through the optional ``laspy`` (``pip install
    gmonet_jax[las]``; .laz also needs a LAZ backend such as ``lazrs``)."""
    try:
        import laspy
    except ImportError:
        raise InputError(f"{path}: reading .las / .laz needs the optional laspy package (pip install "
                         "'gmonet_jax[las]')") from None
    try:
        las = laspy.read(str(path))
    except Exception as e:  # noqa: BLE001 - laspy raises many types for bad or unsupported files
        raise InputError(f"{path}: unreadable LAS/LAZ file ({type(e).__name__}: {e})") from None
    return np.stack([np.asarray(las.x, np.float64), np.asarray(las.y, np.float64),
                     np.asarray(las.z, np.float64)], axis=1)


def load_xyz(path: str | Path) -> np.ndarray:
    """Text points: one ``x y z [...]`` row per line (``#`` comments), float64."""
    path = Path(path)
    text = path.read_text(errors="replace")
    if not any(ln.strip() and not ln.lstrip().startswith("#") for ln in text.splitlines()):
        raise InputError(f"{path}: empty point cloud file")
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except ValueError as e:
        raise InputError(f"{path}: unreadable .xyz text ({e})") from None


def load_points(path: str | Path, dtype=np.float32) -> np.ndarray:
    """Read an (N, 3) point cloud from ``.ply``/``.pcd``/``.xyzn``/``.xyzrgb``/``.pts`` (Open3D), ``.xyz`` (text),
    ``.npy``, KITTI ``.bin``, ``.pth`` (legacy torch pickle) or ``.las``/``.laz`` (optional laspy).

    Returns (N, 3) ``dtype`` (float32; float64 keeps georeferenced coordinates exact) with non-finite rows
    dropped (with a warning). Errors name the file.
    """
    path = require_file(path, f"a point cloud file ({', '.join(POINT_FILE_TYPES)})")
    suffix = path.suffix.lower()
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty file (0 bytes)")
    try:
        if suffix == ".pth":
            pts = load_pth(path)
        elif suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".xyz":
            pts = load_xyz(path)
        elif suffix in (".las", ".laz"):
            pts = load_las(path)
        elif suffix in _OPEN3D_TYPES:
            import open3d as o3d  # lazy: open3d is slow to import

            pcd = o3d.io.read_point_cloud(str(path))
            pts = np.asarray(pcd.points)
            if pts.size == 0:
                raise InputError("no points read (empty or unreadable file)")
        elif suffix == ".bin":
            pts = load_kitti_bin(path)
        else:
            raise InputError(f"unsupported point cloud extension {suffix!r} (use {', '.join(POINT_FILE_TYPES)})")
    except (UnsafePickleError, FileNotFoundError):
        raise
    except (ValueError, EOFError, OSError) as e:
        msg = str(e) or type(e).__name__
        raise InputError(msg if str(path) in msg else f"{path}: {msg}") from None
    return check_points(pts, name=str(path), dtype=dtype)


def check_points(points: Any, name: str = "points", min_points: int = 1, dtype=np.float32) -> np.ndarray:
    """Validate an (N, 3+) array; returns ``dtype`` (N, 3) xyz with NaN/Inf rows dropped (warns when any are)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"{name}: expected an (N, 3) point array, got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"{name}: expected numeric coordinates, got dtype {pts.dtype}")
    pts = pts[:, :3].astype(dtype, copy=False)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        warnings.warn(f"{name}: dropped {bad} of {len(pts)} points with NaN/Inf coordinates", stacklevel=2)
        pts = pts[finite]
    if len(pts) < min_points:
        raise InputError(f"{name}: {len(pts)} valid points, need at least {min_points}")
    return np.ascontiguousarray(pts)
