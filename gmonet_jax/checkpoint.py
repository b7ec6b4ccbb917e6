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

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gmonet_jax.config import Config, config_from_dict, config_to_dict

CONFIG_KEY = "__config_json__"


class Checkpointer:
    """Periodic and best-by-validation checkpoints of a TrainState under ``<workdir>/checkpoints``."""

    def __init__(self, workdir: str | Path, max_to_keep: int = 3, best_mode: str = "max"):
        root = Path(workdir).resolve() / "checkpoints"
        self.latest = ocp.CheckpointManager(
            root / "latest", options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )
        self.best = ocp.CheckpointManager(
            root / "best",
            options=ocp.CheckpointManagerOptions(
                max_to_keep=1, create=True, best_fn=lambda m: m["score"], best_mode=best_mode
            ),
        )

    @staticmethod
    def _args(state, meta):
        return ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))

    def save(self, step: int, state: Any, meta: dict[str, Any]) -> None:
        """Periodic checkpoint (asynchronous; call :meth:`wait` before reading it back)."""
        self.latest.save(step, args=self._args(state, meta), force=True)

    def save_best(self, step: int, state: Any, meta: dict[str, Any], score: float) -> None:
        """Keep ``state`` if ``score`` is the best so far (``best_mode`` says whether higher is better)."""
        self.best.save(step, args=self._args(state, meta), metrics={"score": float(score)}, force=True)

    def wait(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def restore_latest(self, abstract_state: Any) -> tuple[Any, dict[str, Any]] | None:
        """(state, meta) of the newest periodic checkpoint, or None when there is none."""
        step = self.latest.latest_step()
        if step is None:
            return None
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract_state)
        out = self.latest.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target), meta=ocp.args.JsonRestore())
        )
        return out.state, out.meta

    def close(self) -> None:
        self.wait()
        self.latest.close()
        self.best.close()


def _find_step_dir(path: Path) -> Path:
    """Accept a workdir, a ``checkpoints/{latest,best}`` folder or a step folder; return the step folder."""
    path = Path(path).resolve()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if (path / "state").is_dir() and (path / "meta").exists():
        return path
    for sub in ("checkpoints/best", "checkpoints/latest", "best", "latest", ""):
        d = path / sub if sub else path
        if d.is_dir():
            steps = sorted(int(p.name) for p in d.iterdir() if p.name.isdigit() and (p / "state").is_dir())
            if steps:
                return d / str(steps[-1])
    raise FileNotFoundError(
        f"{path}: no orbax checkpoint found (expected <workdir>/checkpoints/{{best,latest}}/<step>/state)"
    )


def load_checkpoint_params(path: str | Path) -> tuple[Any, Config, dict[str, Any]]:
    """Params, config and meta from an orbax checkpoint (workdir, manager folder or step folder).

    Prefers ``checkpoints/best`` over ``checkpoints/latest`` when given a workdir.
    """
    step_dir = _find_step_dir(Path(path))
    ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    out = ckptr.restore(step_dir, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                           meta=ocp.args.JsonRestore()))
    meta = dict(out.meta)
    if "config" not in meta:
        raise ValueError(f"{step_dir}: checkpoint meta has no 'config' (not written by gmonet_jax?)")
    return out.state["params"], config_from_dict(meta["config"]), meta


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
            raise ValueError(f"parameter name collision: {name}")
        flat[name] = np.asarray(leaf)
    return flat


def unflatten_params(flat: dict[str, np.ndarray]) -> dict[str, Any]:
    """{'a/b/c': array} -> nested dicts (the layout flax params use)."""
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, last = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return tree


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
        raise ValueError(f"{path}: the export must be a .npz file")
    arrays = flatten_params(params)
    meta = {"config": config_to_dict(cfg), **(extra_meta or {})}
    arrays[CONFIG_KEY] = np.array(json.dumps(meta, sort_keys=True))
    _atomic_savez(path, arrays)
    return path


def load_numpy(path: str | Path) -> tuple[dict[str, Any], Config]:
    """Inverse of :func:`export_numpy`: (nested params of numpy arrays, Config). Never unpickles."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"exported params not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise ValueError(f"{path}: not a readable .npz export ({e})") from None
    if CONFIG_KEY not in flat:
        raise ValueError(f"{path}: no embedded config ({CONFIG_KEY}); not written by export_numpy")
    meta = json.loads(str(flat.pop(CONFIG_KEY)))
    return unflatten_params(flat), config_from_dict(meta["config"])
