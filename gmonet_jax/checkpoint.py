"""Orbax checkpoints (periodic + best-by-validation, atomic, resumable) and flat numpy export.

Layout of a training workdir::

    <workdir>/checkpoints/latest/<step>/   periodic, ``max_to_keep`` newest
    <workdir>/checkpoints/best/<step>/     the best validation score so far
    each step folder: ``state`` (TrainState pytree) + ``meta`` (JSON: config, epoch, loader position, metrics)

Orbax writes each step into a temporary folder and renames it when complete, so a run killed mid-save never
leaves a checkpoint that looks valid. ``export_numpy`` writes ``name -> array`` params (``/``-joined pytree
paths) plus the config as JSON in one ``.npz`` (also atomically); ``load_numpy`` rebuilds params for ``apply``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import gc
import json
import logging
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import types
import typing
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gmonet_jax.config import Config, check_config, config_from_dict, config_to_dict
from gmonet_jax.errors import InputError, require_file
from gmonet_jax.model import gmonet

CONFIG_KEY = "__config_json__"

logger = logging.getLogger(__name__)


class Checkpointer:
    """Periodic and best-by-validation checkpoints of a TrainState under ``<workdir>/checkpoints``."""

    def __init__(self, workdir: str | Path, max_to_keep: int = 3, best_mode: str = "max"):
        root = Path(workdir).resolve() / "checkpoints"
        self.root = root
        # Orbax names its cross-process barriers after the step folder; the end of an epoch saves the same step
        # into both managers at once, so each manager gets its own barrier prefix (or the second barrier of a
        # multi-process run fails as "already ongoing").
        self.latest = ocp.CheckpointManager(
            root / "latest", options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True,
                multiprocessing_options=ocp.options.MultiprocessingOptions(barrier_sync_key_prefix="latest")),
        )
        self.best = ocp.CheckpointManager(
            root / "best",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1, create=True, best_fn=lambda m: m["score"], best_mode=best_mode,
                multiprocessing_options=ocp.options.MultiprocessingOptions(barrier_sync_key_prefix="best"),
            ),
        )

    @staticmethod
    def _args(state, meta):
        return ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        """Periodic checkpoint (asynchronous; call :meth:`wait` before reading it back)."""
        with _interrupts_deferred():
            self.latest.save(step, args=self._args(state, meta), force=True)

    def save_best(self, step: int, state: Any, meta: dict[str, Any], score: float) -> None:
        """Keep ``state`` if ``score`` is the best so far (``best_mode`` says whether higher is better)."""
        with _interrupts_deferred():
            self.best.save(step, args=self._args(state, meta), metrics={"score": float(score)}, force=True)

    def wait(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def restore_latest(self, abstract_state: Any, log=None) -> tuple[Any, dict[str, Any]] | None:
        """(state, meta) of the newest periodic checkpoint that restores, or None when there is none.

        A step that fails to restore (truncated, deleted or garbled files) is skipped with a message naming the
        step and the reason, and the next older step is tried; :class:`InputError` when every step is broken."""
        log = log or logger.info
        steps = sorted(self.latest.all_steps(), reverse=True)
        if not steps:
            return None
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        reasons = []
        for step in steps:
            try:
                with _stderr_kept_on_success():
                    out = self.latest.restore(step, args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore()))
            except Exception as e:  # noqa: BLE001 - any failure of a step's files means "corrupt step"
                reasons.append(f"step {step}: {_first_line(e)}")
                log(f"[checkpoint] skipping step {step} in {self.root / 'latest'}: it does not restore "
                    f"({_first_line(e)})")
                continue
            return out.state, dict(out.meta)
        raise InputError(f"{self.root / 'latest'}: no periodic checkpoint restores ({'; '.join(reasons)})")

    def close(self) -> None:
        self.wait()
        self.latest.close()
        self.best.close()


@contextlib.contextmanager
def _interrupts_deferred():
    """Hold Ctrl-C (SIGINT) back while orbax starts a save, and raise it as ``KeyboardInterrupt`` right after.

    A ``KeyboardInterrupt`` inside ``CheckpointManager.save`` can land after the save's background threads have
    started but before the manager counts the save as in flight: ``wait_until_finished`` then returns at once,
    ``close`` shuts the executors those threads still need, and they print orbax tracebacks instead of writing
    the step. Off the main thread, or under a handler other than Python's default, nothing changes."""

    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    pending: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if pending:
        raise KeyboardInterrupt


# orbax abandons the metadata coroutines of a restore that fails part-way; they are collected later
_ABANDONED_COROUTINE = re.compile(r"coroutine '[\w.<>]+' was never awaited")


def _drop_closed_loop_noise(hook):
    """An unraisable-exception hook that drops what a failed restore leaves behind - TensorStore's late callbacks
    into orbax's closed asyncio loop (``RuntimeError('Event loop is closed')``) and orbax's never-awaited
    coroutines (a ``RuntimeWarning`` under ``-W error``) - and passes everything else to ``hook``."""

    def filtered(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        if isinstance(exc, RuntimeWarning) and _ABANDONED_COROUTINE.match(str(exc)):
            return
        hook(unraisable)

    return filtered


def _collect_abandoned_restore() -> None:
    """Collect what a failed restore left behind now, quietly: orbax's never-awaited coroutines (a
    ``RuntimeWarning`` when collected, an error under ``-W error``) and asyncio futures whose exception nobody
    retrieved (logged at ERROR). Left to the garbage collector they surface later, in unrelated code."""
    aio = logging.getLogger("asyncio")
    level = aio.level
    aio.setLevel(logging.CRITICAL)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_ABANDONED_COROUTINE.pattern, category=RuntimeWarning)
            gc.collect()
    finally:
        aio.setLevel(level)


@contextlib.contextmanager
def _stderr_kept_on_success():
    """Hold what is written to file descriptor 2 meanwhile (TensorStore prints C-level asyncio tracebacks when
    a broken checkpoint fails to restore); replay it when the block succeeds, drop it when it raises - the
    caller then reports the failure in one line."""

    sys.stderr.flush()
    saved_fd, saved_hook = os.dup(2), sys.unraisablehook
    sys.unraisablehook = _drop_closed_loop_noise(saved_hook)
    with tempfile.TemporaryFile() as buf:
        os.dup2(buf.fileno(), 2)
        ok = False
        try:
            yield
            ok = True
        finally:
            if not ok:
                time.sleep(0.5)  # the failed restore's straggling callbacks arrive a moment later
                _collect_abandoned_restore()
            sys.stderr.flush()
            os.dup2(saved_fd, 2)
            os.close(saved_fd)
            sys.unraisablehook = saved_hook
            if ok:
                buf.seek(0)
                data = buf.read()
                if data:
                    os.write(2, data)


def _first_line(e: BaseException, limit: int = 240) -> str:
    text = (str(e).strip().splitlines() or [type(e).__name__])[0]
    return text if len(text) <= limit else text[:limit] + " ..."


def _step_dirs(path: Path) -> list[Path]:
    """Candidate step folders of a workdir / manager folder / step folder, most preferred first (a workdir's
    best checkpoint, then its periodic ones; newest first within each)."""
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.is_file():
        raise InputError(f"{path}: a file, not an orbax checkpoint folder (a .npz export ends in .npz; a torch "
                         "file must be converted first)")
    if (path / "state").is_dir():
        return [path]
    out = []
    for sub in ("checkpoints/best", "checkpoints/latest", "best", "latest", ""):
        d = path / sub if sub else path
        if d.is_dir():
            steps = sorted((int(p.name) for p in d.iterdir() if p.name.isdigit() and (p / "state").is_dir()),
                           reverse=True)
            out += [d / str(s) for s in steps]
    if not out:
        raise FileNotFoundError(
            f"{path}: no orbax checkpoint found (expected <workdir>/checkpoints/{{best,latest}}/<step>/state)")
    return list(dict.fromkeys(out))


def _find_step_dir(path: Path) -> Path:
    """Accept a workdir, a ``checkpoints/{latest,best}`` folder or a step folder; return the step folder."""
    return _step_dirs(path)[0]


def read_newest_meta(workdir: str | Path) -> dict[str, Any] | None:
    """The JSON meta of the newest periodic checkpoint of a workdir whose meta reads (None when none does)."""
    d = Path(workdir) / "checkpoints" / "latest"
    steps = sorted((int(p.name) for p in d.iterdir() if p.name.isdigit()), reverse=True) if d.is_dir() else []
    for step in steps:
        try:
            out = ocp.Checkpointer(ocp.CompositeCheckpointHandler()).restore(
                d / str(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            return dict(out.meta)
        except Exception:  # noqa: BLE001 - unreadable: try the next older step
            continue
    return None


def _local_target(step_dir: Path) -> Any:
    """The stored state's shapes and dtypes as a restore target on this process's first device, so a checkpoint
    written on several devices (or a GPU) restores on a 1-device CPU (orbax refuses a topology change without)."""
    absl = logging.getLogger("absl")  # orbax warns that the item folder has no step metadata file (it is one up)
    level = absl.level
    absl.setLevel(logging.ERROR)
    try:
        meta = ocp.StandardCheckpointer().metadata(step_dir / "state")
    finally:
        absl.setLevel(level)
    tree = getattr(meta, "tree", None)
    tree = getattr(meta, "item_metadata", meta) if tree is None else tree
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=sharding), tree)


def _restore_step(step_dir: Path) -> tuple[Any, dict[str, Any]]:
    with _stderr_kept_on_success():
        target = _local_target(step_dir)
        ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
        out = ckptr.restore(step_dir, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                               meta=ocp.args.JsonRestore()))
    return out.state, dict(out.meta)


def load_checkpoint_params(path: str | Path) -> tuple[Any, Config, dict[str, Any]]:
    """Params, config and meta from an orbax checkpoint (workdir, manager folder or step folder).

    Prefers ``checkpoints/best`` over ``checkpoints/latest`` when given a workdir. A step that does not restore
    is not silently replaced by another: :class:`InputError` names the broken step, why, and the newest intact
    step that can be passed instead.
    """
    candidates = _step_dirs(Path(path))
    step_dir = candidates[0]
    try:
        state, meta = _restore_step(step_dir)
    except Exception as e:  # noqa: BLE001 - any failure of the step's files
        intact = None
        for other in candidates[1:]:
            try:
                _restore_step(other)
            except Exception:  # noqa: BLE001
                continue
            intact = other
            break
        hint = (f"the intact step {intact.name} can be used: pass {intact}" if intact is not None
                else "no other intact step was found")
        raise InputError(f"checkpoint step {step_dir.name} at {step_dir} is corrupt or incomplete "
                         f"({_first_line(e)}); {hint}") from None
    if "config" not in meta:
        raise InputError(f"{step_dir}: checkpoint meta has no 'config' (not written by gmonet_jax?)")
    return state["params"], config_from_dict(meta["config"]), meta


def load_params(path: str | Path) -> tuple[Any, Config]:
    """(params, config) from either kind of checkpoint: a ``.npz`` export, an orbax workdir / step folder, or the
    name of a model shipped with the package (``gmonet_jax.pretrained``, e.g. "indoor")."""
    from gmonet_jax.pretrained import resolve_checkpoint

    path = Path(resolve_checkpoint(path))
    if path.suffix == ".npz":
        return load_numpy(path)
    params, cfg, _ = load_checkpoint_params(path)
    return params, cfg


def _leaf_name(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def param_shapes(params: Any) -> dict[str, tuple[int, ...]]:
    """{'a/b/c': shape} for a params pytree (arrays or ShapeDtypeStructs)."""
    return {_leaf_name(p): tuple(leaf.shape) for p, leaf in jax.tree_util.tree_flatten_with_path(params)[0]}


def flatten_params(params: Any) -> dict[str, np.ndarray]:
    """Nested params pytree -> {'a/b/c': array}."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        name = _leaf_name(path)
        if name in flat or name == CONFIG_KEY:
            raise InputError(f"parameter name collision: {name}")
        flat[name] = np.asarray(leaf)
    return flat


def tree_skeleton(tree: Any) -> Any:
    """JSON description of a pytree's containers: ``{"dict": {key: ...}}``, ``{"list": [...]}``,
    ``{"tuple": [...]}``, ``null`` for a leaf. Stored in an export so lists come back as lists."""
    if isinstance(tree, dict):
        return {"dict": {str(k): tree_skeleton(v) for k, v in tree.items()}}
    if isinstance(tree, list | tuple):
        return {"list" if isinstance(tree, list) else "tuple": [tree_skeleton(v) for v in tree]}
    return None


def unflatten_params(flat: dict[str, np.ndarray], skeleton: Any = None) -> Any:
    """{'a/b/c': array} -> the nested params. With ``skeleton`` (:func:`tree_skeleton`) the containers are
    rebuilt exactly (lists stay lists); without it every level is a dict (exports older than the skeleton are
    rebuilt against the model's own structure by :func:`load_numpy`)."""
    if skeleton is not None:
        used = set()

        def build(node, prefix):
            if node is None:
                if prefix not in flat:
                    raise InputError(f"export is missing the array {prefix!r} its structure lists")
                used.add(prefix)
                return flat[prefix]
            (kind, body), = node.items()
            join = (lambda k: f"{prefix}/{k}" if prefix else str(k))
            if kind == "dict":
                return {k: build(v, join(k)) for k, v in body.items()}
            items = [build(v, join(i)) for i, v in enumerate(body)]
            return items if kind == "list" else tuple(items)

        tree = build(skeleton, "")
        extra = sorted(set(flat) - used)
        if extra:
            raise InputError(f"export holds arrays its structure does not list: {extra[:5]}")
        return tree
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, last = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return tree


def _like(reference: Any, flat: dict[str, np.ndarray], source: str) -> Any:
    """Arrange ``flat`` in the pytree structure of ``reference`` (matched by leaf name)."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(reference)
    names = [_leaf_name(p) for p, _ in paths]
    missing, extra = sorted(set(names) - set(flat)), sorted(set(flat) - set(names))
    if missing or extra:
        raise InputError(f"{source}: parameters do not match the model its config builds: missing {missing[:5]}, "
                         f"unexpected {extra[:5]}")
    return jax.tree_util.tree_unflatten(treedef, [flat[n] for n in names])


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def export_numpy(params: Any, cfg: Config, path: str | Path, extra_meta: dict[str, Any] | None = None) -> Path:
    """Write flat ``name -> array`` params plus the config JSON to ``path`` (.npz), atomically."""
    path = Path(path)
    if path.suffix != ".npz":
        raise InputError(f"{path}: the export must be a .npz file")
    arrays = flatten_params(params)
    meta = {"config": config_to_dict(cfg), "tree": tree_skeleton(params), **(extra_meta or {})}
    arrays[CONFIG_KEY] = np.array(json.dumps(meta, sort_keys=True))
    _atomic_savez(path, arrays)
    return path


def _type_ok(value: Any, hint: Any) -> bool:
    """Whether a config value read from JSON (lists already tuples) has its field's declared type: bool for bool,
    an int (not a bool) for int, a finite int or float for float, str for str, tuples element by element,
    ``X | None``; a bare ``tuple`` (``model.kernel_points``) holds tuples of finite numbers."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return (value is None and type(None) in args) or any(_type_ok(value, a) for a in args if a is not type(None))
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_type_ok(v, args[0]) for v in value)
        return len(value) == len(args) and all(_type_ok(v, a) for v, a in zip(value, args, strict=True))
    if hint is tuple:
        return isinstance(value, tuple) and all(_type_ok(v, tuple) if isinstance(v, tuple) else _type_ok(v, float)
                                                for v in value)
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if hint is str:
        return isinstance(value, str)
    return True  # a field type this check does not know: the config's own validation decides


def _config_problems(cfg: Config) -> list[str]:
    """Fields of a config read from a file whose values do not have their declared types, else what
    :func:`gmonet_jax.config.check_config` finds (its rules assume the declared types)."""
    problems = []
    if not isinstance(cfg.name, str):
        problems.append(f"name = {cfg.name!r:.80}: expected str")
    for section in dataclasses.fields(cfg):
        sub = getattr(cfg, section.name)
        if not dataclasses.is_dataclass(sub):
            continue
        hints = typing.get_type_hints(type(sub))
        for f in dataclasses.fields(sub):
            value = getattr(sub, f.name)
            if not _type_ok(value, hints[f.name]):
                shown = getattr(hints[f.name], "__name__", None) if typing.get_origin(hints[f.name]) is None else None
                problems.append(f"{section.name}.{f.name} = {value!r:.80}: expected {shown or hints[f.name]}")
    return problems or check_config(cfg)


def _check_arrays(flat: dict[str, np.ndarray], path: Path) -> dict[str, np.ndarray]:
    """The export's arrays as the network's float32: float64 is cast (JAX computes it in float32 anyway), any other
    dtype (float16, integers, bool, ...) refused naming the array - export_numpy writes float32 params only."""
    out = {}
    for name, value in flat.items():
        if value.dtype == np.float32:
            out[name] = value
        elif value.dtype == np.float64:
            out[name] = value.astype(np.float32)
        else:
            raise InputError(f"{path}: array {name!r} has dtype {value.dtype} (shape {value.shape}); the network's "
                             "parameters are float32 (float64 is cast) - not written by export_numpy, or altered")
    return out


def _read_export(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, embedded metadata) of an :func:`export_numpy` file; InputError naming ``path`` when unreadable."""
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # our handle: closed on any error
            flat = {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise InputError(f"{path}: not a readable .npz export ({type(e).__name__}: {_first_line(e)})") from None
    if CONFIG_KEY not in flat:
        raise InputError(f"{path}: no embedded config ({CONFIG_KEY}); not written by export_numpy")
    try:
        meta = json.loads(str(flat.pop(CONFIG_KEY)))
    except ValueError as e:
        raise InputError(f"{path}: unreadable embedded config ({_first_line(e)})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: unreadable embedded config (not a JSON object)")
    return flat, meta


def export_meta(path: str | Path) -> dict[str, Any]:
    """What an :func:`export_numpy` file records beside its config and parameter structure (``export_numpy``'s
    command stores ``step``, ``import_geotransformer`` ``imported_from``); {} for an export without any."""
    _, meta = _read_export(require_file(path, "a .npz params export"))
    return {k: v for k, v in meta.items() if k not in ("config", "tree")}


def load_numpy(path: str | Path) -> tuple[Any, Config]:
    """Inverse of :func:`export_numpy`: (params of numpy arrays in the model's own structure, Config).

    Never unpickles. A truncated or damaged file, a foreign ``.npz``, an array that is not float32 (float64 is cast)
    or a config this version cannot read - an unknown field, a value of the wrong type, one the config's validation
    refuses - gives :class:`InputError` naming the file and the array or field."""
    path = require_file(path, "a .npz params export", " (an orbax checkpoint folder is read without .npz)")
    flat, meta = _read_export(path)
    try:
        cfg = config_from_dict(meta["config"])
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{path}: unreadable embedded config ({_first_line(e)})") from None
    problems = _config_problems(cfg)
    if problems:
        raise InputError(f"{path}: invalid embedded config: " + "; ".join(problems))
    flat = _check_arrays(flat, path)
    if meta.get("tree") is not None:
        try:
            return unflatten_params(flat, meta["tree"]), cfg
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
        except (ValueError, AttributeError, TypeError) as e:
            raise InputError(f"{path}: unreadable parameter structure ({_first_line(e)})") from None
    # an export written before the structure was stored: arrange it like the model the config builds

    reference = jax.eval_shape(lambda: gmonet.init_params(jax.random.PRNGKey(0), cfg.model))
    return _like(reference, flat, str(path)), cfg


# ----------------------------------------------------------------------------------------------------------
# Training workdirs: one run at a time, never two runs mixed
# ----------------------------------------------------------------------------------------------------------

#: files a training run writes at the top of its workdir (besides ``checkpoints/``)
RUN_FILES = ("metrics.jsonl", "curves.png", "config.json", "eval.json", "summary.json")
LOCK_FILE = ".lock"


class WorkdirLock:
    """An exclusive lock on a training workdir (``<workdir>/.lock``, a POSIX record lock).

    The kernel releases it when the process exits in any way (kill -9 included), so a lock is never stale; it
    is not inherited by worker processes. The file holds the owner's pid and command line for the message a
    second run gets."""

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / LOCK_FILE
        self._fh = None

    def acquire(self) -> WorkdirLock:

        fh = open(self.path, "a+")  # noqa: SIM115 - held open for the lock's lifetime
        try:
            fcntl.lockf(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            owner = fh.read().strip() or "unknown process"
            fh.close()
            raise InputError(f"workdir {self.path.parent} is in use by another run ({owner}); wait for it to "
                             "finish or choose another --workdir") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}: {' '.join(sys.argv)}\n")
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        if self._fh is not None:
            import fcntl

            fcntl.lockf(self._fh, fcntl.LOCK_UN)
            self._fh.close()
            self._fh = None

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def previous_run(workdir: str | Path) -> list[str]:
    """What an earlier run left in ``workdir`` (checkpoint steps, run files); empty for a fresh folder."""
    workdir = Path(workdir)
    found = []
    for kind in ("latest", "best"):
        d = workdir / "checkpoints" / kind
        steps = sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []
        if steps:
            found.append(f"{len(steps)} {kind} checkpoint(s), newest step {steps[-1]}")
    found += [name for name in RUN_FILES if (workdir / name).exists()]
    return found


def prepare_workdir(workdir: str | Path, *, resume: bool, overwrite: bool, log=None) -> None:
    """Refuse to start a fresh run over an earlier one unless ``overwrite`` (which deletes its checkpoints and
    run files first); ``resume`` continues it. Call with the workdir locked."""
    log = log or logger.info

    workdir = Path(workdir)
    old = previous_run(workdir)
    if not old or resume:
        return
    if not overwrite:
        raise InputError(f"workdir {workdir} holds an earlier run ({', '.join(old)}); pass --resume to continue "
                         "it, --overwrite to delete it and start afresh, or choose another --workdir")
    log(f"[train] --overwrite: deleting the earlier run in {workdir} ({', '.join(old)})")
    shutil.rmtree(workdir / "checkpoints", ignore_errors=True)
    for name in RUN_FILES:
        (workdir / name).unlink(missing_ok=True)
