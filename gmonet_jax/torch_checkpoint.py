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

Nor is memory spent on the file's word: the pickle yields placeholders (storage, layout, dtype) whose layouts are
checked against their storages' declared sizes - the highest element reached, ``offset + sum((size_i - 1) *
stride_i)``, must lie inside the storage, and a view may not hold more elements than its storage (an expanded
tensor, a zero stride on a dimension of size > 1, is read only while it is no larger than its storage: its copy
never outgrows the file's data). Every zip record's size must equal what the pickle declares and is read no
further (a header that understates a compressed record stops its inflation there); what the read will allocate
(the arrays, the storage being read, the pickle; a legacy file is read whole) must fit ``max_bytes``
(:data:`DEFAULT_MAX_BYTES`, 4 GiB) before any storage is read; and ``load_state_dict(check=...)`` sees every
tensor's name and shape (:class:`TensorInfo`) before any is read (``dry=True``: those infos, nothing read).

numpy has no bfloat16: bfloat16 tensors are returned widened (exactly) to float32.
"""

from __future__ import annotations

import contextlib
import io
import math
import struct
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gmonet_jax.data.io import _ALLOWED_GLOBALS, RestrictedUnpickler, UnsafePickleError
from gmonet_jax.errors import InputError, require_file

__all__ = ["DEFAULT_MAX_BYTES", "TensorInfo", "TorchDType", "load_state_dict", "load_torch_checkpoint"]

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
    """One storage as the pickle declares it; its bytes are read only when a tensor over it is materialised.

    ``root``: the record (zip) or legacy storage key holding the bytes; ``start``: this storage's first byte in it
    (non-zero only for the legacy format's storage views); ``numel``: its elements of ``dtype``.
    """

    __slots__ = ("key", "dtype", "numel", "root", "start", "root_nbytes", "byteorder")

    def __init__(self, key: str, dtype: str, numel: int, byteorder: str, parent: _Storage | None = None,
                 start: int = 0) -> None:
        self.key = key
        self.dtype = dtype
        self.numel = numel
        self.root = key if parent is None else parent.root
        self.start = start
        self.root_nbytes = self.nbytes if parent is None else parent.root_nbytes  # bytes of the root record
        self.byteorder = byteorder  # "<" or ">"

    @property
    def nbytes(self) -> int:
        return self.numel * _itemsize(self.dtype)


class _LazyTensor:
    """A tensor the pickle declares: storage, layout and dtype, checked against the storage's declared size but not
    read. ``problem`` says why it cannot be materialised (raised later, when the tensor's key is known); ``nbytes``
    is what its numpy copy takes. Unhashable, so it cannot hide in a set or a dict key."""

    __slots__ = ("storage", "offset", "size", "stride", "dtype", "problem")
    __hash__ = None  # type: ignore[assignment]

    def __init__(self, storage: _Storage, offset: int, size: tuple[int, ...], stride: tuple[int, ...], dtype: str,
                 problem: str | None) -> None:
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride
        self.dtype, self.problem = dtype, problem

    @property
    def numel(self) -> int:
        return math.prod(self.size)

    @property
    def out_dtype(self) -> np.dtype:
        return TorchDType(self.dtype).numpy_dtype or np.dtype(np.uint8)

    @property
    def nbytes(self) -> int:
        return self.numel * self.out_dtype.itemsize

    def info(self) -> TensorInfo:
        return TensorInfo(self.size, self.out_dtype, self.nbytes)


@dataclass(frozen=True)
class TensorInfo:
    """What a checkpoint declares for one tensor, before any of its bytes are read (``load_*(dry=True)`` and the
    ``check`` of :func:`load_state_dict`): shape, the numpy dtype it would be returned as, and the bytes of that
    array. ``np.shape(info)`` works, so shape-reading code accepts it in place of an array."""

    shape: tuple[int, ...]
    dtype: np.dtype
    nbytes: int

    @property
    def ndim(self) -> int:
        return len(self.shape)


# --- what one file may allocate ------------------------------------------------------------------------------------
#: the default of ``max_bytes``: the most memory reading one checkpoint may take (GeoTransformer's released models
#: need about 0.2 GB). Raise it with ``max_bytes=`` or ``experiments.import_geotransformer --max-gib``.
DEFAULT_MAX_BYTES = 4 * 2**30

# (storage type, key, numel) -> storage, supplied by the zip / legacy reader
StorageSource = Callable[[_StorageType, str, int], _Storage]

_MAX_DIM = 2**48  # a dimension, stride or offset beyond this is no real tensor (and overflows numpy's index math)


def _as_str(value: Any) -> Any:
    """Python 2 pickles give bytes where Python 3 ones give str."""
    return value.decode("ascii", "replace") if isinstance(value, bytes) else value


def _itemsize(dtype: str) -> int:
    return np.dtype(_DTYPE_CODES[dtype]).itemsize


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _int_tuple(value: Any, what: str) -> tuple[int, ...]:
    if not isinstance(value, tuple | list) or not all(_is_int(v) and 0 <= v < _MAX_DIM for v in value):
        raise ValueError(f"tensor {what} {value!r:.200} is not a tuple of non-negative ints (< 2**48)")
    return tuple(int(v) for v in value)


def _layout_problem(storage: _Storage, offset: Any, size: Any, stride: Any, dtype: str) -> str | None:
    """Why the ``(offset, size, stride)`` view (in elements of ``dtype``) does not fit ``storage``; None if it does.

    Refused: negative or non-integer sizes, strides or offset; a highest element index
    ``offset + sum((size_i - 1) * stride_i)`` at or past the storage's end; and a view with more elements than its
    storage (an expanded tensor - a zero stride on a dimension of size > 1 - or overlapping strides): its copy would
    allocate more than the file holds, so an expanded view is read only while it is no larger than its storage."""
    if dtype not in _DTYPE_CODES:
        return f"dtype torch.{dtype} cannot be represented in numpy"
    layout = f"offset {offset!r:.40}, size {size!r:.120}, stride {stride!r:.120}"
    ok = (isinstance(size, tuple | list) and isinstance(stride, tuple | list) and len(size) == len(stride)
          and _is_int(offset) and 0 <= offset < _MAX_DIM
          and all(_is_int(v) and 0 <= v < _MAX_DIM for v in (*size, *stride)))
    if not ok:
        return f"invalid layout ({layout}: sizes, strides and offset must be non-negative ints, one stride per size)"
    n_elem = storage.nbytes // _itemsize(dtype)  # the storage's elements of the tensor's dtype
    numel = math.prod(size)
    if numel == 0:
        return None
    last = offset + sum((d - 1) * s for d, s in zip(size, stride, strict=True))
    if last >= n_elem:
        return (f"layout ({layout}) reaches element {last} of storage '{storage.key}', which holds {n_elem} {dtype} "
                "elements - the storage is too short (damaged or tampered file)")
    if numel > n_elem:
        return (f"an expanded or overlapping view ({layout}: {numel} elements) of storage '{storage.key}', which "
                f"holds only {n_elem} {dtype} elements - refused, its copy would be larger than the data in the file")
    return None


def _materialize(t: _LazyTensor, raw: np.ndarray) -> np.ndarray:
    """Contiguous native-order copy of a checked lazy tensor; ``raw``: its root storage's bytes (1-D uint8)."""
    stored = np.dtype(_DTYPE_CODES[t.dtype]).newbyteorder(t.storage.byteorder)
    if t.numel == 0:
        view = np.empty(t.size, dtype=stored)
    else:
        itemsize = stored.itemsize
        buf = raw[t.storage.start : t.storage.start + t.storage.nbytes]
        flat = buf[: (len(buf) // itemsize) * itemsize].view(stored)
        view = np.lib.stride_tricks.as_strided(flat[t.offset :], shape=t.size,
                                               strides=tuple(s * itemsize for s in t.stride), writeable=False)
    out = np.array(view, dtype=stored.newbyteorder("="), order="C", copy=True)
    if t.dtype == "bfloat16":
        return (out.astype(np.uint32) << np.uint32(16)).view(np.float32)
    if t.dtype == "bool":
        return out != 0
    return out


class _CheckpointUnpickler(RestrictedUnpickler):
    """Restricted unpickler for a checkpoint's object pickle: torch globals become numpy-producing stand-ins.

    ``storages`` resolves a persistent id's storage (declared, not read); tensor rebuilds return
    :class:`_LazyTensor` placeholders that :func:`_finish` checks and materialises. ``eager_bytes``: what the one
    eager rebuild (a device tensor cast from an array of the pickle itself) allocated, within ``max_bytes``.
    """

    def __init__(self, file: io.BytesIO, path: Path, storages: StorageSource,
                 max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        super().__init__(file, source=str(path))
        self._path = path
        self._storages = storages
        self._max_bytes = max_bytes
        self.eager_bytes = 0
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
            raise InputError(f"{self._path}: unknown storage type {storage_type!r:.100} for storage {key!r:.40}")
        if not isinstance(key, str) or not _is_int(numel) or numel < 0:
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
        if not (_is_int(view_offset) and _is_int(view_size) and 0 <= view_offset and 0 <= view_size
                and view_offset + view_size <= numel):
            raise InputError(f"{self._path}: storage view {view!r:.200} lies outside storage {key!r} of {numel} "
                             "elements")
        self._views[view_key] = _Storage(view_key, storage.dtype, view_size, storage.byteorder, parent=storage,
                                         start=storage.start + view_offset * _itemsize(storage.dtype))
        return self._views[view_key]

    # --- tensor rebuild stand-ins ----------------------------------------------------------------------------------
    def _tensor(self, storage: Any, offset: Any, size: Any, stride: Any, dtype: Any = None) -> _LazyTensor:
        if not isinstance(storage, _Storage):
            raise InputError(f"{self._path}: tensor rebuilt from a {type(storage).__name__}, not a storage")
        if dtype is None:
            dtype_name = storage.dtype
        elif isinstance(dtype, TorchDType):
            dtype_name = dtype.name
        else:
            raise InputError(f"{self._path}: tensor dtype {dtype!r:.100} is not a torch dtype")
        problem = _layout_problem(storage, offset, size, stride, dtype_name)
        if problem is None:
            return _LazyTensor(storage, int(offset), tuple(map(int, size)), tuple(map(int, stride)), dtype_name, None)
        return _LazyTensor(storage, 0, (), (), dtype_name, problem)

    def _rebuild_tensor(self, storage: Any, storage_offset: Any, size: Any, stride: Any) -> _LazyTensor:
        return self._tensor(storage, storage_offset, size, stride)

    def _rebuild_tensor_v2(self, storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                           backward_hooks: Any = None, metadata: Any = None) -> _LazyTensor:
        return self._tensor(storage, storage_offset, size, stride)

    def _rebuild_tensor_v3(self, storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any,
                           backward_hooks: Any, dtype: Any, metadata: Any = None) -> _LazyTensor:
        return self._tensor(storage, storage_offset, size, stride, dtype)

    def _tensor_data(self, data: Any) -> Any:
        if not isinstance(data, np.ndarray | _LazyTensor):
            raise InputError(f"{self._path}: parameter data is a {type(data).__name__}, not a tensor")
        return data

    def _rebuild_parameter(self, data: Any, requires_grad: Any = True, backward_hooks: Any = None) -> Any:
        return self._tensor_data(data)

    def _rebuild_parameter_with_state(self, data: Any, requires_grad: Any, backward_hooks: Any, state: Any) -> Any:
        return self._tensor_data(data)

    def _rebuild_device_tensor_from_numpy(self, data: Any, dtype: Any, device: Any, requires_grad: Any) -> Any:
        target = dtype.numpy_dtype if isinstance(dtype, TorchDType) else None
        if not isinstance(data, np.ndarray) or target is None:
            raise InputError(f"{self._path}: invalid device tensor ({type(data).__name__} data, dtype {dtype!r:.50})")
        self.eager_bytes += data.size * target.itemsize  # a cast may widen an array of the pickle 16-fold
        _check_cap(self._path, "a device tensor cast from an array of the pickle", self.eager_bytes, self._max_bytes)
        return np.array(data, dtype=target, order="C", copy=True)

    def _rebuild_from_type_v2(self, func: Any, new_type: Any, args: Any, state: Any = None) -> Any:
        tensor_rebuilds = (self._rebuild_tensor, self._rebuild_tensor_v2, self._rebuild_tensor_v3,
                           self._rebuild_parameter, self._rebuild_parameter_with_state,
                           self._rebuild_device_tensor_from_numpy)
        if func not in tensor_rebuilds or new_type not in _TENSOR_TYPES.values() or not isinstance(args, tuple):
            raise InputError(f"{self._path}: unsupported tensor subclass rebuild ({func!r:.80}, {new_type!r:.80})")
        return self._tensor_data(func(*args))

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


# --- checking and materialising -----------------------------------------------------------------------------------
_MAX_DEPTH = 100  # container nesting of a checkpoint object (a state dict inside a dict: 2)


def _cap_text(max_bytes: int) -> str:
    return (f"the cap of {max_bytes} bytes ({max_bytes / 2**30:.3g} GiB; raise it with max_bytes=, or "
            "--max-gib of experiments.import_geotransformer)")


def _check_cap(path: Path, what: str, nbytes: int, max_bytes: int) -> None:
    if nbytes > max_bytes:
        raise InputError(f"{path}: {what} declares {nbytes} bytes ({nbytes / 2**30:.3g} GiB), above "
                         f"{_cap_text(max_bytes)}")


def _walk(obj: Any, fn: Callable[[str, _LazyTensor], Any], where: str = "", depth: int = 0) -> Any:
    """``obj`` with every lazy tensor ``t`` at key path ``where`` replaced by ``fn(where, t)`` (dicts and lists in
    place, tuples rebuilt); other values are kept."""
    if depth > _MAX_DEPTH:
        raise ValueError(f"containers nested more than {_MAX_DEPTH} deep at {where!r:.200} (or a cycle)")
    if isinstance(obj, _LazyTensor):
        return fn(where, obj)
    join = (lambda k: f"{where}/{k}" if where else str(k))  # noqa: E731
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, _LazyTensor | dict | list | tuple):
                obj[k] = _walk(v, fn, join(k), depth + 1)
        return obj
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            if isinstance(v, _LazyTensor | dict | list | tuple):
                obj[i] = _walk(v, fn, join(i), depth + 1)
        return obj
    if isinstance(obj, tuple) and any(isinstance(v, _LazyTensor | dict | list | tuple) for v in obj):
        return tuple(_walk(v, fn, join(i), depth + 1) for i, v in enumerate(obj))
    return obj


@dataclass
class _Parsed:
    """A checkpoint's object with lazy tensors, and how to read a storage's bytes (``read(root, nbytes)``).
    ``resident``: bytes the reader holds while materialising (the zip's pickle; the whole legacy file);
    ``one_at_a_time``: storages are read one by one (zip: the largest adds to the peak), else they are views of
    the resident bytes."""

    obj: Any
    read: Callable[[str, int], np.ndarray]
    resident: int
    one_at_a_time: bool


def _finish(path: Path, parsed: _Parsed, target: Any, max_bytes: int, dry: bool,
            check: Callable[[dict[str, TensorInfo]], None] | None = None) -> Any:
    """``target`` (``parsed.obj`` or a part of it) with its lazy tensors checked, within the cap, and materialised
    (``dry``: replaced by :class:`TensorInfo`, nothing read). ``check(infos)`` runs before any storage is read."""
    found: dict[int, tuple[str, _LazyTensor]] = {}

    def collect(where: str, t: _LazyTensor) -> _LazyTensor:
        if t.problem is not None:
            raise InputError(f"{path}: tensor {where!r:.200}: {t.problem}")
        found.setdefault(id(t), (where, t))
        return t

    _walk(target, collect)
    tensors = [t for _, t in found.values()]
    root_bytes = {t.storage.root: t.storage.root_nbytes for t in tensors if t.numel}  # the records to read
    out_bytes = sum(t.nbytes for t in tensors)
    largest = max(root_bytes.values(), default=0) if parsed.one_at_a_time else 0
    need = parsed.resident + out_bytes + largest
    if need > max_bytes:
        held = (f"{parsed.resident} for the pickle, {largest} for the largest storage" if parsed.one_at_a_time
                else f"{parsed.resident} for the file, read whole")
        raise InputError(f"{path}: reading its {len(tensors)} tensors would allocate {need} bytes "
                         f"({need / 2**30:.3g} GiB: {out_bytes} for the arrays, {held}), above {_cap_text(max_bytes)}")
    if check is not None:
        check({where: t.info() for where, t in found.values()})
    if dry:
        return _walk(target, lambda where, t: t.info())
    arrays: dict[int, np.ndarray] = {}
    for root, nbytes in root_bytes.items():  # one storage in memory at a time
        raw = parsed.read(root, nbytes)
        for t in tensors:
            if t.numel and t.storage.root == root:
                arrays[id(t)] = _materialize(t, raw)
        del raw
    for t in tensors:
        if not t.numel:
            arrays[id(t)] = _materialize(t, np.zeros(0, np.uint8))
    return _walk(target, lambda where, t: arrays[id(t)])


def _declared_before(path: Path, declared: Mapping[str, _Storage], storage_type: _StorageType, key: str,
                     numel: int) -> _Storage | None:
    """Storage ``key`` when the pickle has declared it before, None at its first declaration; a second declaration
    must repeat the first's dtype and element count (else :class:`InputError`: its bytes could not be both)."""
    known = declared.get(key)
    if known is not None and (known.dtype, known.numel) != (storage_type.dtype, numel):
        raise InputError(f"{path}: storage '{key}' is declared twice, as {known.numel} {known.dtype} and as {numel} "
                         f"{storage_type.dtype} elements")
    return known


def _bounded_read(zf: zipfile.ZipFile, info: zipfile.ZipInfo, nbytes: int) -> bytes:
    """Exactly ``nbytes`` of a record whose header says it holds ``nbytes``: decompression stops there, so a header
    that understates a compressed record's size cannot inflate it past what was checked against the cap."""
    with zf.open(info) as f:
        data = f.read(nbytes)
        extra = f.read(1)  # at the end: the CRC is checked
    if len(data) != nbytes or extra:
        raise ValueError(f"record '{info.filename}' holds {'more' if extra else len(data)} bytes, its header says "
                         f"{nbytes}")
    return data


# --- zip format ----------------------------------------------------------------------------------------------------
def _read_zip(path: Path, zf: zipfile.ZipFile, max_bytes: int) -> _Parsed:
    """The object of an open zip-format checkpoint, with its tensors lazy; the storage records are checked against
    the pickle's declarations and the cap, not read."""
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
        info = zf.getinfo(f"{prefix}byteorder")
        if info.file_size > 16:
            raise InputError(f"{path}: record '{prefix}byteorder' holds {info.file_size} bytes, expected 'little' or "
                             "'big'")
        order = _bounded_read(zf, info, info.file_size).decode("ascii", "replace").strip()
        if order not in ("little", "big"):
            raise InputError(f"{path}: record '{prefix}byteorder' says {order!r:.40}, expected 'little' or 'big'")
        byteorder = "<" if order == "little" else ">"
    cache: dict[str, _Storage] = {}

    def storages(storage_type: _StorageType, key: str, numel: int) -> _Storage:
        known = _declared_before(path, cache, storage_type, key, numel)
        if known is not None:
            return known
        record = f"{prefix}data/{key}"
        if record not in names:
            raise InputError(f"{path}: storage '{key}' referenced by the pickle is missing from the archive "
                             f"(no record '{record}')")
        nbytes = numel * _itemsize(storage_type.dtype)
        _check_cap(path, f"storage '{key}' ({numel} {storage_type.dtype} elements)", nbytes, max_bytes)
        size = zf.getinfo(record).file_size
        if size != nbytes:
            raise InputError(f"{path}: storage record '{record}' holds {size} bytes but the pickle declares {numel} "
                             f"{storage_type.dtype} elements ({nbytes} bytes) - "
                             + ("truncated storage" if size < nbytes else "a record longer than its storage"))
        cache[key] = _Storage(key, storage_type.dtype, numel, byteorder)
        return cache[key]

    info = zf.getinfo(pkl_name)
    _check_cap(path, f"record '{pkl_name}'", info.file_size, max_bytes)
    data = _bounded_read(zf, info, info.file_size)
    unpickler = _CheckpointUnpickler(io.BytesIO(data), path, storages, max_bytes)
    obj = unpickler.load()

    def read(root: str, nbytes: int) -> np.ndarray:
        return np.frombuffer(_bounded_read(zf, zf.getinfo(f"{prefix}data/{root}"), nbytes), dtype=np.uint8)

    return _Parsed(obj, read, len(data) + unpickler.eager_bytes, one_at_a_time=True)


# --- legacy format -------------------------------------------------------------------------------------------------
def _read_legacy(path: Path, data: bytes, max_bytes: int) -> _Parsed:
    buf = io.BytesIO(data)

    def no_storages(storage_type: _StorageType, key: str, numel: int) -> _Storage:
        raise InputError(f"{path}: storage reference outside the checkpoint's object pickle")

    def plain() -> Any:
        return _CheckpointUnpickler(buf, path, no_storages).load()

    with _failures_name_the_file(path, "neither a zip-format nor a legacy torch checkpoint (unreadable pickle: "
                                       "{error})"):
        magic = plain()
    if magic != LEGACY_MAGIC:
        raise InputError(f"{path}: a pickle, but not a torch checkpoint (no torch.save magic number; first object "
                         f"is a {type(magic).__name__})")
    protocol = plain()
    if protocol != LEGACY_PROTOCOL:
        raise InputError(f"{path}: legacy torch checkpoint with unsupported protocol version {protocol!r:.40}")
    plain()  # sys_info: byte order / type sizes of the writer; storages are little-endian regardless
    found: dict[str, _Storage] = {}

    def collect(storage_type: _StorageType, key: str, numel: int) -> _Storage:
        known = _declared_before(path, found, storage_type, key, numel)
        if known is None:
            known = found[key] = _Storage(key, storage_type.dtype, numel, "<")
        return known

    unpickler = _CheckpointUnpickler(buf, path, collect, max_bytes)
    obj = unpickler.load()
    keys = plain()
    if not isinstance(keys, list | tuple):
        raise InputError(f"{path}: legacy checkpoint storage-key list is a {type(keys).__name__}")
    where: dict[str, int] = {}  # storage key -> offset of its bytes in the file
    for key in map(_as_str, keys):
        if key not in found:
            raise InputError(f"{path}: storage {key!r:.40} is listed but not referenced by the pickle")
        head = buf.read(8)
        if len(head) < 8:
            raise InputError(f"{path}: truncated legacy checkpoint (storage '{key}' missing)")
        (count,) = struct.unpack("<q", head)
        if count != found[key].numel:
            raise InputError(f"{path}: storage '{key}' has {count} elements on disk, the pickle declares "
                             f"{found[key].numel}")
        nbytes = found[key].nbytes
        where[key] = buf.tell()
        if where[key] + nbytes > len(data):
            raise InputError(f"{path}: truncated legacy checkpoint (storage '{key}' has {len(data) - where[key]} of "
                             f"{nbytes} bytes)")
        buf.seek(nbytes, io.SEEK_CUR)
    missing = sorted(set(found) - set(where))
    if missing:
        raise InputError(f"{path}: storage '{missing[0]}' referenced by the pickle is missing from the file")

    def read(root: str, nbytes: int) -> np.ndarray:  # a view of the file's bytes: nothing is copied
        return np.frombuffer(data, dtype=np.uint8, count=nbytes, offset=where[root])

    return _Parsed(obj, read, len(data) + unpickler.eager_bytes, one_at_a_time=False)


# --- public API ----------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _failures_name_the_file(path: Path, message: str) -> Iterator[None]:
    """Our own refusals (:class:`InputError`, :class:`UnsafePickleError`) leave the block as they are; any other
    failure in it (a damaged record, a malformed pickle, wrong argument types, ...) becomes an :class:`InputError`
    ``"{path}: {message}"``, ``{error}`` in ``message`` replaced by the failure's type and text."""
    try:
        yield
    except (UnsafePickleError, InputError):
        raise
    except Exception as e:
        raise InputError(f"{path}: " + message.format(error=f"{type(e).__name__}: {e}")) from None


def _read(path: str | Path, max_bytes: int, finish: Callable[[Path, _Parsed], Any]) -> Any:
    """Parse ``path`` (zip or legacy) and return ``finish(path, parsed)`` while the file is open; every failure but
    a refused global or a missing file is an :class:`InputError` naming the file."""
    path = require_file(path, "a torch checkpoint file")
    if not _is_int(max_bytes) or max_bytes < 1:
        raise InputError(f"max_bytes must be a positive number of bytes, got {max_bytes!r}")
    try:
        with path.open("rb") as f:
            head = f.read(512)
        size = path.stat().st_size
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e})") from None
    if not head:
        raise InputError(f"{path}: empty file (0 bytes)")
    if head.startswith(b"PK"):
        try:
            zf = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
            raise InputError(f"{path}: truncated or damaged zip archive ({type(e).__name__}: {e})") from None
        with _failures_name_the_file(path, "damaged zip-format checkpoint ({error})"), zf:
            return finish(path, _read_zip(path, zf, max_bytes))
    if head[257:262] == b"ustar":
        raise InputError(f"{path}: tar archive - the pre-1.0 tar-format torch.save is not supported (re-save it with "
                         "a recent torch)")
    if head[:1] != b"\x80":  # every pickle of protocol >= 2 starts with PROTO
        raise InputError(f"{path}: neither a zip-format nor a legacy torch checkpoint (starts with {head[:8]!r})")
    _check_cap(path, "the legacy-format file (read whole)", size, max_bytes)
    with _failures_name_the_file(path, "damaged legacy torch checkpoint ({error})"):
        return finish(path, _read_legacy(path, path.read_bytes(), max_bytes))


def load_torch_checkpoint(path: str | Path, *, max_bytes: int = DEFAULT_MAX_BYTES, dry: bool = False) -> Any:
    """Read a ``torch.save`` file (zip or legacy format) without torch.

    Returns the saved object with every tensor and ``torch.nn.Parameter`` replaced by a C-contiguous, native-order
    ``numpy.ndarray`` copy of its data (dtype, shape, strides and storage offset applied; bfloat16 widened to
    float32, since numpy has no bfloat16). Containers (dict, OrderedDict, list, tuple) and scalars (str, int, float,
    bool, None) are kept as they are; ``torch.<dtype>`` values come back as :class:`TorchDType`, ``torch.Size`` as
    tuple, ``torch.device`` as str. E.g. ``torch.save({"epoch": 0, "model": model.state_dict()})`` reads back as
    ``{"epoch": 0, "model": OrderedDict(name -> ndarray)}``.

    Nothing is allocated on the file's word alone: every tensor's layout must lie inside its storage and hold no
    more elements than it (an expanded / overlapping view larger than its storage is refused), every zip record's
    size must equal what the pickle declares and is read no further, and the whole read - the arrays, the storage
    being read, the pickle - must fit ``max_bytes`` (default :data:`DEFAULT_MAX_BYTES`, 4 GiB), checked before any
    storage is read. ``dry=True``: :class:`TensorInfo` (shape, dtype, bytes) in place of each tensor, no storage read.

    Raises FileNotFoundError for a missing file, :class:`UnsafePickleError` when the pickle references a global
    outside the allow-list (nothing from the file is run), :class:`InputError` (naming the file, the tensor's key
    and the numbers) for a damaged, truncated, oversized or unsupported file.
    """
    return _read(path, max_bytes, lambda p, parsed: _finish(p, parsed, parsed.obj, max_bytes, dry))


def _describe_top(obj: Any) -> str:
    if isinstance(obj, Mapping):
        keys = list(obj.keys())
        return f"top-level keys: {keys[:20]!r}{' ...' if len(keys) > 20 else ''}"
    return f"the checkpoint holds a {type(obj).__name__}, not a mapping"


def _is_tensor(value: Any) -> bool:
    return isinstance(value, np.ndarray | _LazyTensor)


def _is_array_mapping(obj: Any) -> bool:
    return isinstance(obj, Mapping) and len(obj) > 0 and all(_is_tensor(v) for v in obj.values())


def _select_state(path: Path, obj: Any, key: str | None) -> dict[str, Any]:
    """The flat name -> tensor mapping :func:`load_state_dict` returns, still lazy."""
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
    bad = [k for k, v in state.items() if not isinstance(k, str) or not _is_tensor(v)]
    if bad:
        kinds = ", ".join(f"{k!r}: {type(state[k]).__name__}" for k in bad[:5])
        raise InputError(f"{path}: {where} is not a flat name -> tensor mapping ({len(bad)} entries are not tensors: "
                         f"{kinds}{' ...' if len(bad) > 5 else ''})")
    return dict(state)


def load_state_dict(path: str | Path, key: str | None = None, *, max_bytes: int = DEFAULT_MAX_BYTES,
                    dry: bool = False, check: Callable[[dict[str, TensorInfo]], None] | None = None
                    ) -> dict[str, np.ndarray]:
    """The flat ``name -> numpy array`` state dict of a torch checkpoint (see :func:`load_torch_checkpoint`).

    Returns, as a plain dict in file order: entry ``key`` of the checkpoint when ``key`` is given; otherwise the
    checkpoint itself when it is a mapping of arrays, else its ``"model"`` or (failing that) ``"state_dict"`` entry.
    Only that mapping's tensors are read, within ``max_bytes``. ``check(infos)`` (``name ->`` :class:`TensorInfo`)
    runs before any tensor is read and may refuse the names and shapes by raising; ``dry=True`` returns those
    infos instead of arrays. Raises :class:`InputError` naming the file and listing the top-level keys when no
    such mapping of tensors exists.
    """

    def finish(p: Path, parsed: _Parsed) -> dict[str, Any]:
        return _finish(p, parsed, _select_state(p, parsed.obj, key), max_bytes, dry, check)

    return _read(path, max_bytes, finish)
