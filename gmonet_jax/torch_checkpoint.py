"""Read PyTorch checkpoints (``.pth``, ``.pth.tar``, ``.pt``) without torch: tensors come back as numpy arrays.

Two on-disk layouts written by ``torch.save`` are understood:

* **zip** (the default since torch 1.6): a zip archive holding ``<archive>/data.pkl`` (the pickled object),
  ``<archive>/data/<key>`` (the raw bytes of each storage) and optionally ``<archive>/byteorder`` (``little`` /
  ``big``; absent means little). The pickle refers to storages through persistent ids
  ``('storage', storage_type, key, location, numel)``.
* **legacy** (``_use_new_zipfile_serialization=False``): consecutive pickles - magic number, protocol version,
  system info, the object (persistent ids ``('storage', storage_type, root_key, location, numel,
  view_metadata)``), the list of storage keys - then, for each key in that order, an 8-byte little-endian element
  count followed by the storage bytes.

Pickles can run code, so they are read with a subclass of :class:`gmonet_jax.data.io.RestrictedUnpickler` that
admits only what a checkpoint needs, each mapped onto a numpy-producing stand-in defined here (torch is never
imported and no torch function is ever called):

* tensor rebuilds ``torch._utils._rebuild_tensor`` / ``_rebuild_tensor_v2`` / ``_rebuild_tensor_v3`` /
  ``_rebuild_parameter`` / ``_rebuild_parameter_with_state`` / ``_rebuild_device_tensor_from_numpy`` and
  ``torch._tensor._rebuild_from_type`` / ``_rebuild_from_type_v2`` (with ``torch.Tensor`` /
  ``torch.nn.parameter.Parameter`` as the only admitted types);
* storage types ``torch.<Double|Float|Half|BFloat16|Long|Int|Short|Char|Byte|Bool|ComplexFloat|ComplexDouble>Storage``
  and ``torch.UntypedStorage`` (also under ``torch.cuda``);
* dtypes ``torch.float32``-style (they unpickle to :class:`TorchDType`), ``torch.Size`` (-> tuple) and
  ``torch.device`` (-> str such as ``"cuda:0"``);
* ``collections.OrderedDict`` and the numpy reconstructors of ``gmonet_jax.data.io._ALLOWED_GLOBALS``.

Any other global (``posix.system``, ``builtins.eval``, ...) raises :class:`~gmonet_jax.data.io.UnsafePickleError`
naming it and the file before it can run. Damaged or unsupported input raises
:class:`~gmonet_jax.errors.InputError` naming the file.

numpy has no bfloat16: bfloat16 tensors are returned widened (exactly) to float32.
"""

from __future__ import annotations

import io
import struct
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gmonet_jax.data.io import _ALLOWED_GLOBALS, RestrictedUnpickler, UnsafePickleError
from gmonet_jax.errors import InputError, require_file

__all__ = ["TorchDType", "load_state_dict", "load_torch_checkpoint"]

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # first pickle of a legacy torch.save file
LEGACY_PROTOCOL = 1001  # second pickle

# torch dtype name -> numpy type code of one stored element. bfloat16 is read as its raw 16-bit pattern and widened
# to float32; bool is read as bytes and compared with 0.
_DTYPE_CODES = {
    "float64": "f8",
    "float32": "f4",
    "float16": "f2",
    "bfloat16": "u2",
    "int64": "i8",
    "int32": "i4",
    "int16": "i2",
    "int8": "i1",
    "uint64": "u8",
    "uint32": "u4",
    "uint16": "u2",
    "uint8": "u1",
    "bool": "u1",
    "complex128": "c16",
    "complex64": "c8",
}
_DTYPE_ALIASES = {
    "double": "float64",
    "float": "float32",
    "half": "float16",
    "long": "int64",
    "int": "int32",
    "short": "int16",
    "cdouble": "complex128",
    "cfloat": "complex64",
}
# torch dtypes numpy cannot hold: admitted as names (harmless), refused when a tensor uses them.
_UNSUPPORTED_DTYPES = frozenset(
    {"complex32", "chalf", "qint8", "quint8", "qint32", "quint4x2", "quint2x4", "bits1x8", "bits2x4", "bits4x2",
     "bits8", "bits16", "float8_e4m3fn", "float8_e5m2", "float8_e4m3fnuz", "float8_e5m2fnuz", "float8_e8m0fnu",
     "float4_e2m1fn_x2"}
    | {f"int{b}" for b in range(1, 8)}
    | {f"uint{b}" for b in range(1, 8)}
)
# storage class name -> torch dtype name of its elements (UntypedStorage holds bytes).
_STORAGE_DTYPES = {
    "DoubleStorage": "float64",
    "FloatStorage": "float32",
    "HalfStorage": "float16",
    "BFloat16Storage": "bfloat16",
    "LongStorage": "int64",
    "IntStorage": "int32",
    "ShortStorage": "int16",
    "CharStorage": "int8",
    "ByteStorage": "uint8",
    "BoolStorage": "bool",
    "ComplexFloatStorage": "complex64",
    "ComplexDoubleStorage": "complex128",
    "UntypedStorage": "uint8",
}
_STORAGE_MODULES = ("torch", "torch.cuda")


@dataclass(frozen=True)
class TorchDType:
    """A ``torch.<dtype>`` global found in a checkpoint (e.g. ``torch.float32``), by its canonical torch name.

    ``numpy_dtype`` is the dtype the reader returns for tensors of this type (float32 for bfloat16), or None where
    numpy has no equivalent (float8, quantized, ...).
    """

    name: str

    @property
    def numpy_dtype(self) -> np.dtype | None:
        """The numpy dtype tensors of this torch dtype are returned as; None when unsupported."""
        if self.name == "bfloat16":
            return np.dtype(np.float32)
        if self.name == "bool":
            return np.dtype(np.bool_)
        code = _DTYPE_CODES.get(self.name)
        return None if code is None else np.dtype(code)

    def __repr__(self) -> str:
        return f"torch.{self.name}"


@dataclass(frozen=True)
class _StorageType:
    """Stand-in for a ``torch.*Storage`` class: only its element dtype matters."""

    name: str
    dtype: str


@dataclass(frozen=True)
class _TensorType:
    """Stand-in for ``torch.Tensor`` / ``torch.nn.parameter.Parameter`` (arguments of ``_rebuild_from_type_v2``)."""

    name: str


_TENSOR_TYPES = {
    ("torch", "Tensor"): _TensorType("torch.Tensor"),
    ("torch.nn.parameter", "Parameter"): _TensorType("torch.nn.parameter.Parameter"),
}


class _Storage:
    """Raw bytes of one storage (``raw`` is None while the legacy reader only collects storage ids)."""

    __slots__ = ("key", "dtype", "raw", "byteorder")

    def __init__(self, key: str, dtype: str, raw: np.ndarray | None, byteorder: str) -> None:
        self.key = key
        self.dtype = dtype
        self.raw = raw  # 1-D uint8
        self.byteorder = byteorder  # "<" or ">"


# (storage type, key, numel) -> storage, supplied by the zip / legacy reader
StorageSource = Callable[[_StorageType, str, int], _Storage]


def _as_str(value: Any) -> Any:
    """Python 2 pickles give bytes where Python 3 ones give str."""
    return value.decode("ascii", "replace") if isinstance(value, bytes) else value


def _itemsize(dtype: str) -> int:
    return np.dtype(_DTYPE_CODES[dtype]).itemsize


def _int_tuple(value: Any, what: str) -> tuple[int, ...]:
    if not isinstance(value, tuple | list) or not all(isinstance(v, int) and v >= 0 for v in value):
        raise ValueError(f"tensor {what} {value!r} is not a tuple of non-negative ints")
    return tuple(int(v) for v in value)


def _materialize(storage: _Storage, offset: Any, size: Any, stride: Any, dtype: str, path: Path) -> np.ndarray:
    """Contiguous native-order copy of the ``(offset, size, stride)`` view (in elements of ``dtype``) of a storage."""
    if dtype not in _DTYPE_CODES:
        raise InputError(f"{path}: tensor of dtype torch.{dtype} cannot be represented in numpy")
    size = _int_tuple(size, "size")
    stride = _int_tuple(stride, "stride")
    if len(size) != len(stride) or not isinstance(offset, int) or offset < 0:
        raise InputError(f"{path}: invalid tensor layout (offset {offset!r}, size {size}, stride {stride})")
    stored = np.dtype(_DTYPE_CODES[dtype]).newbyteorder(storage.byteorder)
    itemsize = stored.itemsize
    raw = storage.raw
    assert raw is not None
    n_elem = raw.size // itemsize
    if 0 in size:
        view = np.empty(size, dtype=stored)
    else:
        needed = offset + sum((d - 1) * s for d, s in zip(size, stride, strict=True)) + 1
        if needed > n_elem:
            raise InputError(
                f"{path}: storage '{storage.key}' holds {n_elem} {dtype} elements but a tensor of shape {size} "
                f"(stride {stride}, offset {offset}) needs {needed} - the storage is too short (damaged file?)"
            )
        flat = raw[: n_elem * itemsize].view(stored)
        view = np.lib.stride_tricks.as_strided(
            flat[offset:], shape=size, strides=tuple(s * itemsize for s in stride), writeable=False
        )
    out = np.array(view, dtype=stored.newbyteorder("="), order="C", copy=True)
    if dtype == "bfloat16":
        return (out.astype(np.uint32) << np.uint32(16)).view(np.float32)
    if dtype == "bool":
        return out != 0
    return out


class _CheckpointUnpickler(RestrictedUnpickler):
    """Restricted unpickler for a checkpoint's object pickle: torch globals become numpy-producing stand-ins.

    ``storages`` resolves a persistent id's storage; with ``dry=True`` tensor rebuilds return None (the legacy reader
    first walks the pickle only to learn which storages exist and their types).
    """

    def __init__(self, file: io.BytesIO, path: Path, storages: StorageSource, dry: bool = False) -> None:
        super().__init__(file, source=str(path))
        self._path = path
        self._storages = storages
        self._dry = dry
        self._views: dict[str, _Storage] = {}
        self._rebuilders: dict[tuple[str, str], Callable[..., Any]] = {
            ("torch._utils", "_rebuild_tensor"): self._rebuild_tensor,
            ("torch._utils", "_rebuild_tensor_v2"): self._rebuild_tensor_v2,
            ("torch._utils", "_rebuild_tensor_v3"): self._rebuild_tensor_v3,
            ("torch._utils", "_rebuild_parameter"): self._rebuild_parameter,
            ("torch._utils", "_rebuild_parameter_with_state"): self._rebuild_parameter_with_state,
            ("torch._utils", "_rebuild_device_tensor_from_numpy"): self._rebuild_device_tensor_from_numpy,
            ("torch._tensor", "_rebuild_from_type"): self._rebuild_from_type,
            ("torch._tensor", "_rebuild_from_type_v2"): self._rebuild_from_type_v2,
            ("torch", "Size"): _torch_size,
            ("torch", "device"): _torch_device,
        }

    # --- globals ---------------------------------------------------------------------------------------------------
    def find_class(self, module: str, name: str) -> Any:
        """The stand-in for an admitted global; raises UnsafePickleError / InputError for anything else."""
        key = (module, name)
        if key in self._rebuilders:
            return self._rebuilders[key]
        if key in _TENSOR_TYPES:
            return _TENSOR_TYPES[key]
        if module in _STORAGE_MODULES and name.endswith("Storage"):
            if name in _STORAGE_DTYPES:
                return _StorageType(name, _STORAGE_DTYPES[name])
            raise InputError(f"{self._path}: unknown or unsupported storage type '{module}.{name}' (readable: "
                             f"{', '.join(sorted(_STORAGE_DTYPES))})")
        if module == "torch":
            canonical = _DTYPE_ALIASES.get(name, name)
            if canonical in _DTYPE_CODES or canonical in _UNSUPPORTED_DTYPES:
                return TorchDType(canonical)
        if module in ("torch._utils", "torch._tensor") and name.startswith("_rebuild_"):
            raise InputError(f"{self._path}: unsupported tensor kind '{module}.{name}' (sparse, quantized, nested, "
                             "meta or wrapper-subclass tensors cannot be read without torch)")
        if key in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._path}: refusing to load global '{module}.{name}' - a PyTorch checkpoint needs only tensor/storage "
            "rebuild functions, OrderedDict and numpy reconstructors; the file may be trying to run code (it was "
            "not run)"
        )

    # --- storages --------------------------------------------------------------------------------------------------
    def persistent_load(self, pid: Any) -> _Storage:
        """The storage a ``('storage', type, key, location, numel[, view_metadata])`` persistent id names."""
        if not isinstance(pid, tuple) or len(pid) not in (5, 6) or _as_str(pid[0]) != "storage":
            raise InputError(f"{self._path}: unexpected persistent id {pid!r:.200} (expected a storage reference)")
        storage_type, key, numel = pid[1], _as_str(pid[2]), pid[4]
        if not isinstance(storage_type, _StorageType):
            raise InputError(f"{self._path}: unknown storage type {storage_type!r:.100} for storage {key!r}")
        if not isinstance(key, str) or not isinstance(numel, int) or numel < 0:
            raise InputError(f"{self._path}: invalid storage reference {pid!r:.200}")
        storage = self._storages(storage_type, key, numel)
        view = pid[5] if len(pid) == 6 else None
        if view is None:
            return storage
        # legacy storage views (torch < 1.0): (view_key, offset, size) in elements of the root storage
        if not (isinstance(view, tuple) and len(view) == 3 and all(isinstance(v, int | str | bytes) for v in view)):
            raise InputError(f"{self._path}: invalid storage view metadata {view!r:.200}")
        view_key, view_offset, view_size = _as_str(view[0]), view[1], view[2]
        if view_key in self._views:
            return self._views[view_key]
        if not (isinstance(view_offset, int) and isinstance(view_size, int) and 0 <= view_offset
                and 0 <= view_size and view_offset + view_size <= numel):
            raise InputError(f"{self._path}: storage view {view!r} lies outside storage {key!r} of {numel} elements")
        raw = storage.raw
        if raw is not None:
            itemsize = _itemsize(storage.dtype)
            raw = raw[view_offset * itemsize : (view_offset + view_size) * itemsize]
        self._views[view_key] = _Storage(view_key, storage.dtype, raw, storage.byteorder)
        return self._views[view_key]

    # --- tensor rebuild stand-ins ----------------------------------------------------------------------------------
    def _tensor(self, storage: Any, offset: Any, size: Any, stride: Any, dtype: Any = None) -> np.ndarray | None:
        if self._dry:
            return None
        if not isinstance(storage, _Storage):
            raise InputError(f"{self._path}: tensor rebuilt from a {type(storage).__name__}, not a storage")
        if dtype is None:
            dtype_name = storage.dtype
        elif isinstance(dtype, TorchDType):
            dtype_name = dtype.name
        else:
            raise InputError(f"{self._path}: tensor dtype {dtype!r:.100} is not a torch dtype")
        return _materialize(storage, offset, size, stride, dtype_name, self._path)

    def _rebuild_tensor(self, storage: Any, storage_offset: Any, size: Any, stride: Any) -> np.ndarray | None:
        return self._tensor(storage, storage_offset, size, stride)

    def _rebuild_tensor_v2(self, storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                           backward_hooks: Any = None, metadata: Any = None) -> np.ndarray | None:
        return self._tensor(storage, storage_offset, size, stride)

    def _rebuild_tensor_v3(self, storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any,
                           backward_hooks: Any, dtype: Any, metadata: Any = None) -> np.ndarray | None:
        return self._tensor(storage, storage_offset, size, stride, dtype)

    def _tensor_data(self, data: Any) -> np.ndarray | None:
        if self._dry:
            return None
        if not isinstance(data, np.ndarray):
            raise InputError(f"{self._path}: parameter data is a {type(data).__name__}, not a tensor")
        return data

    def _rebuild_parameter(self, data: Any, requires_grad: Any = True, backward_hooks: Any = None) -> Any:
        return self._tensor_data(data)

    def _rebuild_parameter_with_state(self, data: Any, requires_grad: Any, backward_hooks: Any, state: Any) -> Any:
        return self._tensor_data(data)

    def _rebuild_device_tensor_from_numpy(self, data: Any, dtype: Any, device: Any, requires_grad: Any) -> Any:
        if self._dry:
            return None
        target = dtype.numpy_dtype if isinstance(dtype, TorchDType) else None
        if not isinstance(data, np.ndarray) or target is None:
            raise InputError(f"{self._path}: invalid device tensor ({type(data).__name__} data, dtype {dtype!r:.50})")
        return np.array(data, dtype=target, order="C", copy=True)

    def _rebuild_from_type_v2(self, func: Any, new_type: Any, args: Any, state: Any = None) -> Any:
        tensor_rebuilds = (self._rebuild_tensor, self._rebuild_tensor_v2, self._rebuild_tensor_v3,
                           self._rebuild_parameter, self._rebuild_parameter_with_state,
                           self._rebuild_device_tensor_from_numpy)
        if func not in tensor_rebuilds or new_type not in _TENSOR_TYPES.values() or not isinstance(args, tuple):
            raise InputError(f"{self._path}: unsupported tensor subclass rebuild ({func!r:.80}, {new_type!r:.80})")
        return self._tensor_data(func(*args)) if not self._dry else None

    def _rebuild_from_type(self, func: Any, new_type: Any, args: Any, state: Any = None) -> Any:
        return self._rebuild_from_type_v2(func, new_type, args, state)


def _torch_size(dims: Any = ()) -> tuple[int, ...]:
    """Stand-in for ``torch.Size``: a plain tuple of ints."""
    return _int_tuple(dims, "torch.Size")


def _torch_device(kind: Any, index: Any = None) -> str:
    """Stand-in for ``torch.device``: its string form (``"cpu"``, ``"cuda:0"``)."""
    if not isinstance(kind, str) or not (index is None or isinstance(index, int)):
        raise ValueError(f"invalid torch.device({kind!r:.50}, {index!r:.50})")
    return kind if index is None else f"{kind}:{index}"


# --- zip format ----------------------------------------------------------------------------------------------------
def _load_zip(path: Path) -> Any:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise InputError(f"{path}: truncated or damaged zip archive ({type(e).__name__}: {e})") from None
    try:
        with zf:
            return _read_zip(path, zf)
    except (UnsafePickleError, InputError):
        raise
    except Exception as e:  # damaged record, malformed pickle, wrong argument types, ...
        raise InputError(f"{path}: damaged zip-format checkpoint ({type(e).__name__}: {e})") from None


def _read_zip(path: Path, zf: zipfile.ZipFile) -> Any:
    """The object of an open zip-format checkpoint."""
    names = zf.namelist()
    pickles = [n for n in names if n == "data.pkl" or (n.endswith("/data.pkl") and n.count("/") == 1)]
    if not pickles:
        raise InputError(f"{path}: zip archive without a '<archive>/data.pkl' record, so not a torch.save "
                         f"checkpoint (records: {names[:6]}{' ...' if len(names) > 6 else ''})")
    top = names[0].split("/", 1)[0] + "/data.pkl"
    pkl_name = top if top in pickles else pickles[0]
    prefix = pkl_name[: -len("data.pkl")]
    if f"{prefix}constants.pkl" in names or any(n.startswith(f"{prefix}code/") for n in names):
        raise InputError(f"{path}: TorchScript archive (torch.jit.save), not a torch.save checkpoint - load it "
                         "with torch.jit.load and save model.state_dict() with torch.save")
    byteorder = "<"
    if f"{prefix}byteorder" in names:
        order = zf.read(f"{prefix}byteorder").decode("ascii", "replace").strip()
        if order not in ("little", "big"):
            raise InputError(f"{path}: record '{prefix}byteorder' says {order!r:.40}, expected 'little' or 'big'")
        byteorder = "<" if order == "little" else ">"
    cache: dict[str, _Storage] = {}

    def storages(storage_type: _StorageType, key: str, numel: int) -> _Storage:
        if key in cache:
            return cache[key]
        record = f"{prefix}data/{key}"
        if record not in names:
            raise InputError(f"{path}: storage '{key}' referenced by the pickle is missing from the archive "
                             f"(no record '{record}')")
        raw = zf.read(record)
        nbytes = numel * _itemsize(storage_type.dtype)
        if len(raw) < nbytes:
            raise InputError(f"{path}: storage record '{record}' holds {len(raw)} bytes but the pickle declares "
                             f"{numel} {storage_type.dtype} elements ({nbytes} bytes) - truncated storage")
        cache[key] = _Storage(key, storage_type.dtype, np.frombuffer(raw, dtype=np.uint8)[:nbytes], byteorder)
        return cache[key]

    return _CheckpointUnpickler(io.BytesIO(zf.read(pkl_name)), path, storages).load()


# --- legacy format -------------------------------------------------------------------------------------------------
def _load_legacy(path: Path, data: bytes) -> Any:
    buf = io.BytesIO(data)

    def no_storages(storage_type: _StorageType, key: str, numel: int) -> _Storage:
        raise InputError(f"{path}: storage reference outside the checkpoint's object pickle")

    def plain() -> Any:
        return _CheckpointUnpickler(buf, path, no_storages).load()

    try:
        magic = plain()
    except (UnsafePickleError, InputError):
        raise
    except Exception as e:
        raise InputError(f"{path}: neither a zip-format nor a legacy torch checkpoint (unreadable pickle: "
                         f"{type(e).__name__}: {e})") from None
    if magic != LEGACY_MAGIC:
        raise InputError(f"{path}: a pickle, but not a torch checkpoint (no torch.save magic number; first object "
                         f"is a {type(magic).__name__})")
    try:
        protocol = plain()
        if protocol != LEGACY_PROTOCOL:
            raise InputError(f"{path}: legacy torch checkpoint with unsupported protocol version {protocol!r:.40}")
        plain()  # sys_info: byte order / type sizes of the writer; storages are little-endian regardless
        start = buf.tell()

        found: dict[str, tuple[_StorageType, int]] = {}

        def collect(storage_type: _StorageType, key: str, numel: int) -> _Storage:
            found[key] = (storage_type, numel)
            return _Storage(key, storage_type.dtype, None, "<")

        _CheckpointUnpickler(buf, path, collect, dry=True).load()
        keys = plain()
        if not isinstance(keys, list | tuple):
            raise InputError(f"{path}: legacy checkpoint storage-key list is a {type(keys).__name__}")
        raw: dict[str, np.ndarray] = {}
        for key in map(_as_str, keys):
            if key not in found:
                raise InputError(f"{path}: storage {key!r:.40} is listed but not referenced by the pickle")
            storage_type, numel = found[key]
            head = buf.read(8)
            if len(head) < 8:
                raise InputError(f"{path}: truncated legacy checkpoint (storage '{key}' missing)")
            (count,) = struct.unpack("<q", head)
            if count != numel:
                raise InputError(f"{path}: storage '{key}' has {count} elements on disk, the pickle declares {numel}")
            nbytes = count * _itemsize(storage_type.dtype)
            blob = buf.read(nbytes)
            if len(blob) < nbytes:
                raise InputError(f"{path}: truncated legacy checkpoint (storage '{key}' has {len(blob)} of "
                                 f"{nbytes} bytes)")
            raw[key] = np.frombuffer(blob, dtype=np.uint8)

        def storages(storage_type: _StorageType, key: str, numel: int) -> _Storage:
            if key not in raw:
                raise InputError(f"{path}: storage '{key}' referenced by the pickle is missing from the file")
            return _Storage(key, found[key][0].dtype, raw[key], "<")

        buf.seek(start)
        return _CheckpointUnpickler(buf, path, storages).load()
    except (UnsafePickleError, InputError):
        raise
    except Exception as e:
        raise InputError(f"{path}: damaged legacy torch checkpoint ({type(e).__name__}: {e})") from None


# --- public API ----------------------------------------------------------------------------------------------------
def load_torch_checkpoint(path: str | Path) -> Any:
    """Read a ``torch.save`` file (zip or legacy format) without torch.

    Returns the saved object with every tensor and ``torch.nn.Parameter`` replaced by a C-contiguous, native-order
    ``numpy.ndarray`` copy of its data (dtype, shape, strides and storage offset applied; bfloat16 widened to
    float32, since numpy has no bfloat16). Containers (dict, OrderedDict, list, tuple) and scalars (str, int, float,
    bool, None) are kept as they are; ``torch.<dtype>`` values come back as :class:`TorchDType`, ``torch.Size`` as
    tuple, ``torch.device`` as str. E.g. ``torch.save({"epoch": 0, "model": model.state_dict()})`` reads back as
    ``{"epoch": 0, "model": OrderedDict(name -> ndarray)}``.

    Raises FileNotFoundError for a missing file, :class:`UnsafePickleError` when the pickle references a global
    outside the allow-list (nothing from the file is run), :class:`InputError` (naming the file) for a damaged,
    truncated or unsupported file.
    """
    path = require_file(path, "a torch checkpoint file")
    try:
        with path.open("rb") as f:
            head = f.read(512)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    if not head:
        raise InputError(f"{path}: empty file (0 bytes)")
    if head.startswith(b"PK"):
        return _load_zip(path)
    if head[257:262] == b"ustar":
        raise InputError(f"{path}: tar archive - the pre-1.0 tar-format torch.save is not supported (re-save it with "
                         "a recent torch)")
    if head[:1] != b"\x80":  # every pickle of protocol >= 2 starts with PROTO
        raise InputError(f"{path}: neither a zip-format nor a legacy torch checkpoint (starts with {head[:8]!r})")
    return _load_legacy(path, path.read_bytes())


def _describe_top(obj: Any) -> str:
    if isinstance(obj, Mapping):
        keys = list(obj.keys())
        return f"top-level keys: {keys[:20]!r}{' ...' if len(keys) > 20 else ''}"
    return f"the checkpoint holds a {type(obj).__name__}, not a mapping"


def _is_array_mapping(obj: Any) -> bool:
    return isinstance(obj, Mapping) and len(obj) > 0 and all(isinstance(v, np.ndarray) for v in obj.values())


def load_state_dict(path: str | Path, key: str | None = None) -> dict[str, np.ndarray]:
    """The flat ``name -> numpy array`` state dict of a torch checkpoint (see :func:`load_torch_checkpoint`).

    Returns, as a plain dict in file order: entry ``key`` of the checkpoint when ``key`` is given; otherwise the
    checkpoint itself when it is a mapping of arrays, else its ``"model"`` or (failing that) ``"state_dict"`` entry.
    Raises :class:`InputError` naming the file and listing the top-level keys when no such mapping of arrays exists.
    """
    path = Path(path)
    obj = load_torch_checkpoint(path)
    if key is not None:
        if not isinstance(obj, Mapping) or key not in obj:
            raise InputError(f"{path}: no entry {key!r} in the checkpoint ({_describe_top(obj)})")
        state, where = obj[key], f"entry {key!r}"
    elif _is_array_mapping(obj):
        state, where = obj, "checkpoint"
    else:
        found = [k for k in ("model", "state_dict") if isinstance(obj, Mapping) and isinstance(obj.get(k), Mapping)]
        if not found:
            raise InputError(f"{path}: no state dict found - not a mapping of tensors and no 'model' / 'state_dict' "
                             f"entry ({_describe_top(obj)}); pass key= to pick one")
        state, where = obj[found[0]], f"entry {found[0]!r}"
    if not isinstance(state, Mapping):
        raise InputError(f"{path}: {where} is a {type(state).__name__}, not a name -> tensor mapping")
    bad = [k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, np.ndarray)]
    if bad:
        kinds = ", ".join(f"{k!r}: {type(state[k]).__name__}" for k in bad[:5])
        raise InputError(f"{path}: {where} is not a flat name -> tensor mapping ({len(bad)} entries are not tensors: "
                         f"{kinds}{' ...' if len(bad) > 5 else ''})")
    return dict(state)
