"""gmonet_jax.torch_checkpoint: torch-free reading of torch.save files (zip and legacy formats).

The crafted checkpoints are written here with the standard library only: stand-in classes defined in this module
are pickled (protocol 2, whose GLOBAL opcode names the module and the name as plain text lines) and their global
names are then rewritten to the torch ones (``torch._utils._rebuild_tensor_v2``, ``torch.FloatStorage``, ...).
"""

from __future__ import annotations

import io
import itertools
import os
import pickle
import struct
import time
import tracemalloc
import zipfile
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gmonet_jax.data.io import UnsafePickleError
from gmonet_jax.errors import InputError
from gmonet_jax.paths import shared_data_dir
from gmonet_jax.torch_checkpoint import (
    LEGACY_MAGIC,
    LEGACY_PROTOCOL,
    TensorInfo,
    load_state_dict,
    load_torch_checkpoint,
)

# --- writing torch-format pickles without torch -----------------------------------------------------------------------
_TARGETS: dict[str, tuple[str, str]] = {}  # stand-in class name in this module -> (torch module, torch name)


def _standin(module: str, name: str) -> type:
    """A module-level class that pickles as global ``module.name`` once :func:`_retarget` has rewritten it."""
    local = f"_torch__{module.replace('.', '_')}__{name}"
    cls = type(local, (), {"__module__": __name__, "__qualname__": local})
    globals()[local] = cls  # pickle checks that the class is reachable under its name
    _TARGETS[local] = (module, name)
    return cls


def _retarget(data: bytes) -> bytes:
    """Rewrite the stand-ins' GLOBAL opcodes (``c<module>\\n<name>\\n``) to the torch names."""
    for local, (module, name) in _TARGETS.items():
        data = data.replace(f"c{__name__}\n{local}\n".encode(), f"c{module}\n{name}\n".encode())
    assert f"c{__name__}\n".encode() not in data, "a stand-in was pickled without a torch name"
    return data


REBUILD_V2 = _standin("torch._utils", "_rebuild_tensor_v2")
REBUILD_V3 = _standin("torch._utils", "_rebuild_tensor_v3")
REBUILD_PARAMETER = _standin("torch._utils", "_rebuild_parameter")
REBUILD_PARAMETER_STATE = _standin("torch._utils", "_rebuild_parameter_with_state")
REBUILD_FROM_TYPE_V2 = _standin("torch._tensor", "_rebuild_from_type_v2")
REBUILD_SPARSE = _standin("torch._utils", "_rebuild_sparse_tensor")
TENSOR_TYPE = _standin("torch", "Tensor")
TORCH_UINT16 = _standin("torch", "uint16")
TORCH_COMPLEX128 = _standin("torch", "complex128")
REBUILD_DEVICE = _standin("torch._utils", "_rebuild_device_tensor_from_numpy")
STORAGE = {
    name: _standin("torch", name)
    for name in ("FloatStorage", "DoubleStorage", "HalfStorage", "BFloat16Storage", "LongStorage", "IntStorage",
                 "ShortStorage", "CharStorage", "ByteStorage", "BoolStorage", "ComplexFloatStorage",
                 "ComplexDoubleStorage", "UntypedStorage", "QInt8Storage", "NoSuchStorage")
}
_KEYS = itertools.count()


class Store:
    """A storage: ``array`` holds its elements (numel = array.size, or its byte count for an untyped storage)."""

    def __init__(self, array: np.ndarray, storage: str, key: str | None = None, view: Any = None) -> None:
        self.array = np.ascontiguousarray(array).ravel()
        self.storage = storage
        self.key = str(next(_KEYS)) if key is None else key
        self.numel = self.array.nbytes if storage == "UntypedStorage" else self.array.size
        self.view = view  # legacy view metadata (view_key, offset, size) or None

    def raw(self, order: str = "<") -> bytes:
        return self.array.astype(self.array.dtype.newbyteorder(order)).tobytes()


class Tensor:
    """Pickles as ``_rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())``."""

    def __init__(self, store: Store, offset: int, size: tuple, stride: tuple) -> None:
        self.args = (store, offset, size, stride, False, OrderedDict())

    def __reduce__(self):
        return REBUILD_V2, self.args


class Call:
    """Pickles as ``func(*args)`` - a free-form reduce for the rarer rebuild functions."""

    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def tensor(array: np.ndarray, storage: str) -> Tensor:
    """A contiguous tensor owning a fresh storage."""
    shape = array.shape
    strides = tuple(int(np.prod(shape[i + 1 :])) for i in range(len(shape)))
    return Tensor(Store(array, storage), 0, shape, strides)


class _Pickler(pickle.Pickler):
    """Emits storage persistent ids (5-tuples for the zip format, 6-tuples for the legacy one)."""

    def __init__(self, file: io.BytesIO, legacy: bool, fix_imports: bool = True) -> None:
        super().__init__(file, protocol=2, fix_imports=fix_imports)
        self.legacy = legacy
        self.stores: dict[str, Store] = {}

    def persistent_id(self, obj: Any) -> Any:
        if not isinstance(obj, Store):
            return None
        self.stores[obj.key] = obj
        pid = ("storage", STORAGE[obj.storage], obj.key, "cpu", obj.numel)
        return pid + (obj.view,) if self.legacy else pid


def _dump(obj: Any, legacy: bool, fix_imports: bool = True) -> tuple[bytes, dict[str, Store]]:
    """Protocol-2 pickle of ``obj`` (``fix_imports`` as torch.save leaves it: builtins are named ``__builtin__``)."""
    buf = io.BytesIO()
    pickler = _Pickler(buf, legacy, fix_imports)
    pickler.dump(obj)
    return _retarget(buf.getvalue()), pickler.stores


def write_zip(path: Path, obj: Any, byteorder: str | None = "little", skip_keys: tuple = (),
              short_keys: tuple = (), pickle_name: str = "data.pkl", fix_imports: bool = True) -> Path:
    """A zip-format checkpoint as torch >= 1.6 writes it (storage bytes in ``byteorder``; absent when None)."""
    data, stores = _dump(obj, legacy=False, fix_imports=fix_imports)
    order = ">" if byteorder == "big" else "<"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"archive/{pickle_name}", data)
        if byteorder is not None:
            zf.writestr("archive/byteorder", byteorder)
        for key, store in stores.items():
            raw = store.raw(order)
            if key not in skip_keys:
                zf.writestr(f"archive/data/{key}", raw[: len(raw) // 2] if key in short_keys else raw)
        zf.writestr("archive/version", "3\n")
    return path


def write_legacy(path: Path, obj: Any, fix_imports: bool = True) -> Path:
    """A legacy (pre-zip) checkpoint: magic, protocol, sys_info, object, key list, then count + bytes per key."""
    data, stores = _dump(obj, legacy=True, fix_imports=fix_imports)
    buf = io.BytesIO()
    sys_info = {"protocol_version": LEGACY_PROTOCOL, "little_endian": True,
                "type_sizes": {"short": 2, "int": 4, "long": 4}}
    for head in (LEGACY_MAGIC, LEGACY_PROTOCOL, sys_info):
        pickle.dump(head, buf, protocol=2)
    buf.write(data)
    keys = sorted(stores)
    pickle.dump(keys, buf, protocol=2)
    for key in keys:
        buf.write(struct.pack("<q", stores[key].numel))
        buf.write(stores[key].raw("<"))
    path.write_bytes(buf.getvalue())
    return path


def _assert_same(got: Any, want: Any) -> None:
    """Equal structure; arrays equal in dtype, shape, values, C-contiguous and writeable."""
    assert type(got) is type(want), (type(got), type(want))
    if isinstance(want, np.ndarray):
        assert got.dtype == want.dtype and got.shape == want.shape, (got.dtype, got.shape, want.dtype, want.shape)
        np.testing.assert_array_equal(got, want)
        assert got.flags.c_contiguous and got.flags.writeable
    elif isinstance(want, dict):
        assert list(got) == list(want)
        for k in want:
            _assert_same(got[k], want[k])
    elif isinstance(want, list | tuple):
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            _assert_same(g, w)
    else:
        assert got == want


# --- the real GeoTransformer snapshots --------------------------------------------------------------------------------
def _reference(name: str) -> Path:
    data = shared_data_dir()
    if data is None:
        pytest.skip("shared data folder not present (../shared/data); set GMONET_SHARED_DATA")
    folder = data.parent / "reference" / name
    if not (folder / "snapshot.pth.tar").is_file() or not (folder / "state_dict.npz").is_file():
        pytest.skip(f"{folder} (snapshot.pth.tar + state_dict.npz) not present")
    return folder


@pytest.mark.parametrize("name, n_tensors", [("geotransformer_3dmatch_small", 269),
                                             ("geotransformer_kitti_small", None)])
def test_real_snapshot_matches_npz(name, n_tensors):
    folder = _reference(name)
    ckpt = load_torch_checkpoint(folder / "snapshot.pth.tar")
    assert isinstance(ckpt, dict) and ckpt["epoch"] == 0 and ckpt["iteration"] == 0
    assert isinstance(ckpt["model"], OrderedDict)
    state = load_state_dict(folder / "snapshot.pth.tar")
    with np.load(folder / "state_dict.npz", allow_pickle=False) as ref:
        names = list(ref.keys())
        if n_tensors is not None:
            assert len(names) == n_tensors
        assert list(state) == names
        for k in names:
            want = ref[k]
            assert state[k].dtype == want.dtype and state[k].shape == want.shape, k
            np.testing.assert_array_equal(state[k], want, err_msg=k)
            assert state[k].flags.c_contiguous


def test_truncated_real_snapshot(tmp_path):
    data = (_reference("geotransformer_3dmatch_small") / "snapshot.pth.tar").read_bytes()
    cut = tmp_path / "snapshot.pth.tar"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated or damaged zip") as e:
        load_torch_checkpoint(cut)
    assert str(cut) in str(e.value)


# --- crafted files: round trips ---------------------------------------------------------------------------------------
def _bf16_bits(values: np.ndarray) -> np.ndarray:
    return (values.astype(np.float32).view(np.uint32) >> 16).astype(np.uint16)


def _zip_content() -> tuple[Any, Any]:
    """(object to pickle, expected reader output) covering every dtype and the rebuild variants."""
    rng = np.random.default_rng(0)
    obj: dict[str, Any] = OrderedDict()
    want: dict[str, Any] = OrderedDict()
    typed = {
        "FloatStorage": rng.standard_normal((2, 3)).astype(np.float32),
        "DoubleStorage": rng.standard_normal(5),
        "HalfStorage": rng.standard_normal((3, 2)).astype(np.float16),
        "LongStorage": np.array([[-(2**40), 3], [7, 2**62]], dtype=np.int64),
        "IntStorage": np.array([-5, 0, 2**30], dtype=np.int32),
        "ShortStorage": np.array([-300, 300], dtype=np.int16),
        "CharStorage": np.array([-128, 5, 127], dtype=np.int8),
        "ByteStorage": np.array([0, 200, 255], dtype=np.uint8),
        "ComplexFloatStorage": np.array([1 + 2j, -3.5j], dtype=np.complex64),
        "ComplexDoubleStorage": np.array([[1e-300 + 1j]], dtype=np.complex128),
    }
    for name, arr in typed.items():
        obj[name] = tensor(arr, name)
        want[name] = arr
    bf16 = np.array([[1.5, -2.0, 0.15625], [256.0, -0.0078125, 0.0]], dtype=np.float32)
    obj["bfloat16"] = tensor(_bf16_bits(bf16), "BFloat16Storage")
    want["bfloat16"] = bf16  # widened to float32
    bools = np.array([True, False, True, True])
    obj["bool"] = tensor(bools.view(np.uint8), "BoolStorage")
    want["bool"] = bools
    # a transposed view at an offset, sharing its storage with a contiguous tensor
    base = np.arange(20, dtype=np.float32)
    shared = Store(base, "FloatStorage")
    obj["full"] = Tensor(shared, 0, (20,), (1,))
    want["full"] = base
    obj["view"] = Tensor(shared, 2, (3, 4), (1, 4))
    want["view"] = np.lib.stride_tricks.as_strided(base[2:], (3, 4), (4, 16)).copy()
    obj["scalar"] = Tensor(shared, 7, (), ())
    want["scalar"] = np.array(7.0, dtype=np.float32)
    obj["empty"] = Tensor(shared, 0, (0, 3), (3, 1))
    want["empty"] = np.zeros((0, 3), np.float32)
    obj["expanded"] = Tensor(shared, 5, (2, 3), (0, 1))  # stride 0, as Tensor.expand saves it
    want["expanded"] = np.array([[5, 6, 7], [5, 6, 7]], np.float32)
    # parameters and the newer rebuild functions
    weight = rng.standard_normal((4,)).astype(np.float32)
    obj["param"] = Call(REBUILD_PARAMETER, tensor(weight, "FloatStorage"), True, OrderedDict())
    want["param"] = weight
    obj["param_state"] = Call(REBUILD_PARAMETER_STATE, tensor(weight, "FloatStorage"), True, OrderedDict(), {})
    want["param_state"] = weight
    u16 = np.array([[1, 65535], [258, 0]], dtype=np.uint16)
    obj["v3_uint16"] = Call(REBUILD_V3, Store(u16, "UntypedStorage"), 0, (2, 2), (2, 1), False, OrderedDict(),
                            TORCH_UINT16)
    want["v3_uint16"] = u16
    t = tensor(weight, "FloatStorage")
    obj["subclass"] = Call(REBUILD_FROM_TYPE_V2, REBUILD_V2, TENSOR_TYPE, t.args, {})
    want["subclass"] = weight
    return obj, want


@pytest.mark.parametrize("byteorder", ["little", None, "big"])
def test_zip_round_trip(tmp_path, byteorder):
    tensors, want_tensors = _zip_content()
    obj = {"epoch": 3, "model": tensors, "meta": {"name": "x", "lr": 0.5, "flags": [True, None], "shape": (1, 2)}}
    want = {"epoch": 3, "model": want_tensors,
            "meta": {"name": "x", "lr": 0.5, "flags": [True, None], "shape": (1, 2)}}
    path = write_zip(tmp_path / f"ckpt_{byteorder}.pth", obj, byteorder=byteorder)
    _assert_same(load_torch_checkpoint(path), want)
    _assert_same(load_state_dict(path), dict(want_tensors))


def test_big_endian_equals_little(tmp_path):
    obj, _ = _zip_content()
    little = load_torch_checkpoint(write_zip(tmp_path / "le.pth", obj, byteorder="little"))
    big = load_torch_checkpoint(write_zip(tmp_path / "be.pth", obj, byteorder="big"))
    assert (tmp_path / "le.pth").read_bytes() != (tmp_path / "be.pth").read_bytes()
    _assert_same(big, little)


def test_legacy_round_trip(tmp_path):
    weights = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    base = np.arange(30, dtype=np.float32) * 0.5
    shared = Store(base, "FloatStorage")
    counts = np.array([[-1, 2**40], [3, 4]], dtype=np.int64)
    obj = {
        "epoch": 5,
        "model": OrderedDict(
            [
                ("conv.weight", tensor(weights, "FloatStorage")),
                ("conv.view", Tensor(shared, 3, (4, 2), (1, 6))),  # non-contiguous, offset 3
                ("conv.flat", Tensor(shared, 0, (30,), (1,))),  # same storage, whole
                ("bn.num_batches_tracked", tensor(counts, "LongStorage")),
                ("fc.weight", Call(REBUILD_PARAMETER, tensor(weights.T.copy(), "FloatStorage"), True, OrderedDict())),
            ]
        ),
        "optimizer": {"state": {0: {"step": 10}}, "param_groups": [{"lr": 0.1, "params": [0, 1]}]},
    }
    want_model = OrderedDict(
        [
            ("conv.weight", weights),
            ("conv.view", np.lib.stride_tricks.as_strided(base[3:], (4, 2), (4, 24)).copy()),
            ("conv.flat", base),
            ("bn.num_batches_tracked", counts),
            ("fc.weight", weights.T.copy()),
        ]
    )
    path = write_legacy(tmp_path / "legacy.pth", obj)
    assert not zipfile.is_zipfile(path)
    got = load_torch_checkpoint(path)
    _assert_same(got, {"epoch": 5, "model": want_model, "optimizer": obj["optimizer"]})
    assert got["model"]["conv.view"][1, 0] == base[4] and got["model"]["conv.view"][0, 1] == base[9]
    _assert_same(load_state_dict(path), dict(want_model))


def test_legacy_storage_views(tmp_path):
    """Pre-1.0 legacy pids carry view metadata (view_key, offset, size) into the root storage."""
    base = np.arange(10, dtype=np.float64)
    view = Store(base, "DoubleStorage", key="root", view=("root_view", 4, 5))
    path = write_legacy(tmp_path / "views.pth", {"v": Tensor(view, 1, (2, 2), (2, 1))})
    _assert_same(load_torch_checkpoint(path), {"v": np.array([[5.0, 6.0], [7.0, 8.0]])})


# --- crafted files: refusals and damage -------------------------------------------------------------------------------
class Evil:
    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _evils(marker: Path) -> list[tuple[str, Evil]]:
    return [
        (os.system.__module__ + ".system", Evil(os.system, f"touch {marker}")),
        ("builtins.eval", Evil(eval, f"__import__('os').system('touch {marker}')")),
        ("builtins.getattr", Evil(getattr, "x", "upper")),
    ]


@pytest.mark.parametrize("fix_imports", [True, False], ids=["py2-names", "py3-names"])
@pytest.mark.parametrize("which", [0, 1, 2])
@pytest.mark.parametrize("layout", ["zip", "legacy"])
def test_code_running_pickle_refused(tmp_path, which, layout, fix_imports):
    marker = tmp_path / "pwned"
    name, evil = _evils(marker)[which]
    if fix_imports:  # protocol 2 as torch.save writes it names the builtins module '__builtin__'
        name = name.replace("builtins.", "__builtin__.")
    obj = {"model": OrderedDict(w=tensor(np.ones(2, np.float32), "FloatStorage")), "x": evil}
    path = (write_zip if layout == "zip" else write_legacy)(tmp_path / "evil.pth", obj, fix_imports=fix_imports)
    module, attr = name.rsplit(".", 1)
    assert f"c{module}\n{attr}\n".encode() in path.read_bytes()  # the file really references that global
    with pytest.raises(UnsafePickleError) as e:
        load_torch_checkpoint(path)
    assert f"'{name}'" in str(e.value) and str(path) in str(e.value)
    with pytest.raises(UnsafePickleError):
        load_state_dict(path)
    assert not marker.exists()


def test_truncated_crafted_zip(tmp_path):
    path = write_zip(tmp_path / "ok.pth", {"w": tensor(np.ones((50, 50), np.float32), "FloatStorage")})
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 10, 3):
        short = tmp_path / f"cut{cut}.pth"
        short.write_bytes(data[:cut])
        with pytest.raises(InputError, match="truncated or damaged zip") as e:
            load_torch_checkpoint(short)
        assert str(short) in str(e.value)


def test_damaged_storage_bytes(tmp_path):
    payload = np.arange(64, dtype=np.float32) + 1000
    path = write_zip(tmp_path / "crc.pth", {"w": tensor(payload, "FloatStorage")})
    data = bytearray(path.read_bytes())
    at = bytes(data).find(payload.tobytes())
    assert at > 0
    data[at + 5] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="damaged zip-format") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)


def test_zip_without_data_pkl(tmp_path):
    path = write_zip(tmp_path / "nopkl.pth", {"w": tensor(np.ones(3, np.float32), "FloatStorage")},
                     pickle_name="other.pkl")
    with pytest.raises(InputError, match="data.pkl") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)


def test_missing_storage_record(tmp_path):
    t = tensor(np.ones(3, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "missing.pth", {"w": t}, skip_keys=(t.args[0].key,))
    with pytest.raises(InputError, match=f"storage '{t.args[0].key}'.*missing") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)


def test_storage_too_short(tmp_path):
    t = tensor(np.ones(8, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "short.pth", {"w": t}, short_keys=(t.args[0].key,))
    with pytest.raises(InputError, match="truncated storage") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)
    # a layout reaching past the end of an intact storage
    path = write_zip(tmp_path / "oob.pth", {"w": Tensor(Store(np.ones(6, np.float32), "FloatStorage"), 2, (2, 3),
                                                        (3, 1))})
    with pytest.raises(InputError, match="too short") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("write", [write_zip, write_legacy], ids=["zip", "legacy"])
def test_a_storage_declared_twice(tmp_path, write):
    """One storage key declared as 4 float32 and as 4 int32 elements (the same 16 bytes) is refused, in both
    formats; declared twice alike, it is one storage that both tensors view."""
    floats, ints = (Store(np.zeros(4, dtype), storage, key="k") for dtype, storage in ((np.float32, "FloatStorage"),
                                                                                         (np.int32, "IntStorage")))
    path = write(tmp_path / "twice.pth", {"a": Tensor(floats, 0, (4,), (1,)), "b": Tensor(ints, 0, (4,), (1,))})
    with pytest.raises(InputError, match="storage 'k' is declared twice, as 4 float32 and as 4 int32 elements") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)
    shared = Store(np.arange(4, dtype=np.float32), "FloatStorage", key="k")
    path = write(tmp_path / "shared.pth", {"a": Tensor(shared, 0, (4,), (1,)), "b": Tensor(shared, 1, (2,), (1,))})
    _assert_same(load_torch_checkpoint(path), {"a": np.arange(4, dtype=np.float32),
                                               "b": np.array([1, 2], np.float32)})


@pytest.mark.parametrize("storage", ["QInt8Storage", "NoSuchStorage"])
def test_unknown_storage_type(tmp_path, storage):
    path = write_zip(tmp_path / "qint.pth", {"w": tensor(np.ones(3, np.int8), storage)})
    with pytest.raises(InputError, match=f"storage type 'torch.{storage}'") as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)


def test_unsupported_tensor_kind(tmp_path):
    path = write_zip(tmp_path / "sparse.pth", {"w": Call(REBUILD_SPARSE, 1, 2)})
    with pytest.raises(InputError, match="_rebuild_sparse_tensor"):
        load_torch_checkpoint(path)


def test_truncated_legacy(tmp_path):
    path = write_legacy(tmp_path / "legacy.pth", {"w": tensor(np.ones(100, np.float32), "FloatStorage")})
    data = path.read_bytes()
    for cut, what in ((len(data) - 7, "truncated legacy"), (len(data) - 400 - 6, "truncated legacy"),
                      (60, "damaged legacy")):
        short = tmp_path / f"cut{cut}.pth"
        short.write_bytes(data[:cut])
        with pytest.raises(InputError, match=what) as e:
            load_torch_checkpoint(short)
        assert str(short) in str(e.value)


@pytest.mark.parametrize("content", [b"", b"hello world\n", pickle.dumps([1, 2], protocol=2), b"\x80\x02garbage"])
def test_neither_format(tmp_path, content):
    path = tmp_path / "junk.pth"
    path.write_bytes(content)
    with pytest.raises(InputError) as e:
        load_torch_checkpoint(path)
    assert str(path) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        load_torch_checkpoint(tmp_path / "nowhere.pth")
    with pytest.raises(FileNotFoundError, match="nowhere.pth"):
        load_state_dict(tmp_path / "nowhere.pth")


# --- load_state_dict selection ----------------------------------------------------------------------------------------
def test_state_dict_selection(tmp_path):
    w = np.arange(3, dtype=np.float32)

    def sd() -> OrderedDict:
        return OrderedDict(w=tensor(w, "FloatStorage"))

    for name, obj, key in [("plain", sd(), None), ("model", {"epoch": 1, "model": sd()}, None),
                           ("state_dict", {"state_dict": sd(), "step": 2}, None),
                           ("ema", {"model": {"junk": 1}, "ema": sd()}, "ema")]:
        got = load_state_dict(write_zip(tmp_path / f"{name}.pth", obj), key=key)
        assert type(got) is dict and list(got) == ["w"], name
        np.testing.assert_array_equal(got["w"], w)

    path = write_zip(tmp_path / "none.pth", {"weights": sd(), "epoch": 1})
    with pytest.raises(InputError, match=r"'weights', 'epoch'") as e:
        load_state_dict(path)
    assert str(path) in str(e.value)
    with pytest.raises(InputError, match="no entry 'ema'"):
        load_state_dict(path, key="ema")
    path = write_zip(tmp_path / "nested.pth", {"model": {"enc": sd()}})
    with pytest.raises(InputError, match="not a flat name -> tensor mapping"):
        load_state_dict(path)


# --- hostile files: nothing is allocated on the file's word alone ---------------------------------------------------
class _Budget:
    """Peak traced memory (numpy arrays and Python objects) and time inside a ``with`` block."""

    def __enter__(self) -> _Budget:
        tracemalloc.start()
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.seconds = time.perf_counter() - self.t0
        self.peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()

    def check(self, mb: float = 100, seconds: float = 5) -> None:
        assert self.peak < mb * 2**20, f"peak {self.peak / 2**20:.1f} MB"
        assert self.seconds < seconds, f"{self.seconds:.1f} s"


def _refused(path: Path, match: str, **kw: Any) -> InputError:
    """The InputError (naming ``path``) that reading ``path`` raises, within 100 MB and 5 s."""
    with _Budget() as b, pytest.raises(InputError, match=match) as e:
        load_state_dict(path, **kw)
    b.check()
    assert str(path) in str(e.value)
    return e.value


def test_zero_stride_tensor_is_not_expanded(tmp_path):
    """The 657-byte file of issue #34: one float whose tensor declares 2.5e8 elements of stride 0 (1 GB as a copy)."""
    one = Store(np.ones(1, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "zero_stride.pth.tar", {"model": OrderedDict(w=Tensor(one, 0, (250_000_000,), (0,)))})
    assert path.stat().st_size < 1000
    err = _refused(path, "expanded or overlapping view")
    assert "'w'" in str(err) and "250000000 elements" in str(err) and "holds only 1 float32" in str(err)
    # overlapping strides inflate alike (sliding windows over 2000 elements: 1e6 of them)
    base = Store(np.ones(2000, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "overlap.pth", {"w": Tensor(base, 0, (1000, 1000), (1, 1))})
    _refused(path, r"'w'.*1000000 elements.*holds only 2000")


@pytest.mark.parametrize("offset, size, stride, match", [
    (10**9, (2,), (1,), r"reaches element 1000000001 of storage .* holds 6 float32"),
    (0, (2, 3), (10**6, 1), r"reaches element 1000002 of storage"),
    (6, (1,), (1,), "reaches element 6 of storage"),
    (0, (3,), (-1,), "invalid layout"),
    (-1, (2,), (1,), "invalid layout"),
    (0, (-2,), (1,), "invalid layout"),
    (0, (2, 3), (1,), "invalid layout"),
    (0, (True, 2), (1, 1), "invalid layout"),
])
def test_layout_outside_its_storage(tmp_path, offset, size, stride, match):
    store = Store(np.ones(6, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "bad_layout.pth", {"model": {"enc.weight": Tensor(store, offset, size, stride)}})
    err = _refused(path, match)
    assert "'enc.weight'" in str(err)


def _raw_zip(path: Path, entries: list[tuple[str, int, bytes, int, int]]) -> Path:
    """A zip archive written record by record: (name, method, payload, crc, declared uncompressed size) - so a
    header may say what the payload is not."""
    out, central = bytearray(), bytearray()
    for name, method, payload, crc, size in entries:
        n = name.encode()
        offset = len(out)
        out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0, crc, len(payload), size, len(n), 0)
        out += n + payload
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0, 0, crc, len(payload), size,
                               len(n), 0, 0, 0, 0, 0, offset) + n
    out += central + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(central),
                                 len(out), 0)
    path.write_bytes(bytes(out))
    return path


def _zeros_deflate(mib: int) -> bytes:
    """A raw deflate stream of ``mib`` MiB of zeros, about 1 KB per MiB (full-flush segments repeated)."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    segment = c.compress(bytes(2**20)) + c.flush(zlib.Z_FULL_FLUSH)
    return segment * mib + c.flush()


def _bomb(path: Path, numel: int, declared: int, names: tuple[str, ...] = ("w",)) -> Path:
    """A checkpoint whose one storage record is 1 MB of deflate that inflates to 1 GiB, its header declaring
    ``declared`` bytes, the pickle ``numel`` float32 elements; a tensor of each name over the whole storage."""
    store = Store(np.zeros(1, np.float32), "FloatStorage", key="0")
    store.numel = numel
    data, _ = _dump({"model": OrderedDict((n, Tensor(store, 0, (numel,), (1,))) for n in names)}, legacy=False)
    bomb = _zeros_deflate(1024)
    assert len(bomb) < 1.1 * 2**20
    crc = zlib.crc32(bytes(declared)) if declared <= 2**20 else 0  # what the header's bytes hold; else never read
    return _raw_zip(path, [("archive/data.pkl", 0, data, zlib.crc32(data), len(data)),
                           ("archive/byteorder", 0, b"little", zlib.crc32(b"little"), 6),
                           ("archive/data/0", zipfile.ZIP_DEFLATED, bomb, crc, declared)])


def test_zip_bomb_is_not_inflated(tmp_path):
    gib = 2**30
    # an honest header: 1 GiB, as the pickle declares - above the cap, refused before a byte is inflated
    err = _refused(_bomb(tmp_path / "bomb.pth", gib // 4, gib), r"storage '0'.*1073741824 bytes.*above the cap",
                   max_bytes=256 * 2**20)
    assert "max_bytes" in str(err)
    # the pickle declares less than the record: refused on the sizes
    _refused(_bomb(tmp_path / "longer.pth", 1024, gib), "holds 1073741824 bytes but the pickle declares 1024 float32")
    # within the default cap, a check on the names refuses it before any storage is read
    seen = []

    def geotransformer_only(infos):
        seen.append(dict(infos))
        raise InputError(f"{tmp_path / 'named.pth'}: not a GeoTransformer state_dict")

    _refused(_bomb(tmp_path / "named.pth", gib // 4, gib), "not a GeoTransformer", check=geotransformer_only)
    assert seen == [{"w": TensorInfo((gib // 4,), np.dtype(np.float32), gib)}]
    # a header that understates the record: the read stops at its 4096 bytes, the rest is never inflated
    path = _bomb(tmp_path / "lying.pth", 1024, 4096)
    with _Budget() as b:
        got = load_state_dict(path)
    b.check()
    np.testing.assert_array_equal(got["w"], np.zeros(1024, np.float32))


def test_declared_storage_above_the_cap(tmp_path):
    store = Store(np.ones(4, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "big.pth", {"w": Tensor(store, 0, (4,), (1,))})
    data = path.read_bytes()
    # the pickle declares 2**31 floats (8 GiB) for a record of 16 bytes: the cap speaks first
    store.numel = 2**31
    huge = write_zip(tmp_path / "huge.pth", {"w": Tensor(store, 0, (4,), (1,))})
    assert len(huge.read_bytes()) >= len(data) - 8
    err = _refused(huge, r"storage '\d+' \(2147483648 float32 elements\) declares 8589934592 bytes")
    assert "4 GiB" in str(err)
    # the same storage four times over, as four full copies, against a cap below their sum
    store = Store(np.ones(2**20, np.float32), "FloatStorage")
    path = write_zip(tmp_path / "copies.pth", {f"w{i}": Tensor(store, 0, (2**20,), (1,)) for i in range(4)})
    _refused(path, r"its 4 tensors would allocate \d+ bytes .*16777216 for the arrays", max_bytes=12 * 2**20)
    assert len(load_state_dict(path, max_bytes=24 * 2**20)) == 4
    # a legacy file is read whole: its size counts
    legacy = write_legacy(tmp_path / "legacy.pth", {"w": tensor(np.ones(2**18, np.float32), "FloatStorage")})
    _refused(legacy, "legacy-format file", max_bytes=2**20)
    _refused(legacy, r"would allocate \d+ bytes .*1048576 for the arrays, \d+ for the file", max_bytes=2 * 2**20)
    assert load_state_dict(legacy, max_bytes=3 * 2**20)["w"].shape == (2**18,)
    with pytest.raises(InputError, match="max_bytes must be a positive"):
        load_state_dict(legacy, max_bytes=0)


def test_dry_reads_no_storage(tmp_path):
    """dry=True gives every tensor's shape, dtype and bytes without reading a storage: a damaged storage record
    (CRC) is not noticed, a full read is refused."""
    obj, want = _zip_content()
    path = write_zip(tmp_path / "ok.pth", {"epoch": 1, "model": obj})
    infos = load_state_dict(path, dry=True)
    assert list(infos) == list(want)
    for name, info in infos.items():
        assert isinstance(info, TensorInfo) and info.shape == want[name].shape and info.dtype == want[name].dtype
        assert info.nbytes == want[name].nbytes and np.shape(info) == want[name].shape
    whole = load_torch_checkpoint(path, dry=True)
    assert whole["epoch"] == 1 and whole["model"]["view"] == TensorInfo((3, 4), np.dtype(np.float32), 48)
    payload = np.arange(64, dtype=np.float32) + 1000
    path = write_zip(tmp_path / "crc.pth", {"w": tensor(payload, "FloatStorage")})
    data = bytearray(path.read_bytes())
    data[bytes(data).find(payload.tobytes()) + 5] ^= 0xFF
    path.write_bytes(bytes(data))
    assert load_state_dict(path, dry=True)["w"].shape == (64,)
    with pytest.raises(InputError, match="damaged zip-format"):
        load_state_dict(path)


def test_device_tensor_cast_within_the_cap(tmp_path):
    """A tensor rebuilt from an array of the pickle itself, cast to its dtype: the cast may widen it 16-fold."""
    data = np.arange(2**20, dtype=np.uint8)
    path = write_zip(tmp_path / "device.pth", {"w": Call(REBUILD_DEVICE, data, TORCH_COMPLEX128, "cpu", False)})
    got = load_state_dict(path)["w"]
    assert got.dtype == np.complex128 and got.shape == (2**20,) and got[3] == 3
    _refused(path, "a device tensor cast from an array of the pickle declares 16777216 bytes",
             max_bytes=8 * 2**20)
