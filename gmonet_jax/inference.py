"""The trained network as a feature provider for registration (``describe_fn`` of registration.evaluate).

``NetworkDescriber(params, cfg)(sample)`` builds the pair's pyramid (no augmentation), runs the jitted network
and returns the fine-level points, features and sampling scores (matching score x overlap score, paper
Sec. IV-B) of both clouds with padding removed. Construct it from a checkpoint with :func:`from_checkpoint`.

A config with empty ``data.neighbor_limits`` (an imported GeoTransformer KITTI model: the reference calibrates
them on its training data and does not publish them) gets them calibrated on the first pair the describer is
given (80th percentile of the radius-neighbour counts of both clouds, ``data.pyramid.calibrate_neighbor_limits``),
logged in one line and kept for every later pair, so one network shape serves them all.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from gmonet_jax.checkpoint import load_params, param_shapes
from gmonet_jax.config import Config, with_learned_eval
from gmonet_jax.data.batch import PairSample
from gmonet_jax.data.loader import make_batch
from gmonet_jax.data.pyramid import calibrate_neighbor_limits
from gmonet_jax.data.sources import turn_source
from gmonet_jax.executables import Executables
from gmonet_jax.geometry import rotation_group
from gmonet_jax.model import gmonet
from gmonet_jax.registration.device import register_lgr
from gmonet_jax.registration.estimators import Description, Registration, lgr_registration
from gmonet_jax.registration.evaluate import network_description
from gmonet_jax.registration.lgr.config import LGRConfig

_apply = jax.jit(gmonet.apply, static_argnames=("config",))


@functools.partial(jax.jit, static_argnames=("fine_level",))
def _register_lgr(outputs, patches, lengths, config: LGRConfig, *, fine_level: int):
    return register_lgr(outputs, patches, lengths, fine_level, config)


logger = logging.getLogger(__name__)

#: ``$GMONET_COMPILATION_CACHE``: the folder of the persistent compilation cache, or one of these to turn it off
CACHE_ENV, CACHE_OFF = "GMONET_COMPILATION_CACHE", ("0", "off", "false", "no", "")
_cache_folder: list[Path | None] = []  # set once per process by use_compilation_cache
_executables: list[Executables] = []  # the network's and LGR's compiled executables (same folder, "executables/")


def use_compilation_cache(folder: str | Path | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache, once per process, so that a network compiled for a batch
    shape in one process is read back by the next instead of compiled again (a user's second ``register`` of
    new scans pays no compile). ``folder``: default ``$GMONET_COMPILATION_CACHE``, else
    ``<$GMONET_CACHE or ~/.cache/gmonet_jax>/xla``; ``GMONET_COMPILATION_CACHE=off`` turns it off. A cache folder
    the user set for JAX itself (``JAX_COMPILATION_CACHE_DIR`` / ``jax_compilation_cache_dir``) is kept. Returns
    the folder in use, None when off. Inside it ``executables/`` keeps the network's and LGR's compiled
    executables (:mod:`gmonet_jax.executables`), so the next process neither traces nor lowers them. (JAX's
    threshold for caching a compile stays its own, 1 s: executables loaded from both caches into one process
    can clash over kernel names, and a registration compiles nothing else that slow.)"""
    if _cache_folder:
        return _cache_folder[0]
    env = os.environ.get(CACHE_ENV)
    chosen: Path | None
    if jax.config.jax_compilation_cache_dir:
        chosen = Path(jax.config.jax_compilation_cache_dir)
    elif folder is None and env is not None and env.strip().lower() in CACHE_OFF:
        chosen = None
    else:
        from gmonet_jax.data.synthetic.cache import cache_base_dir

        chosen = Path(folder or env or cache_base_dir() / "xla").expanduser()
        try:
            chosen.mkdir(parents=True, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", str(chosen))
        except OSError as e:  # a read-only home: compile every time, say so once
            logger.warning(f"no persistent compilation cache ({chosen}: {e.strerror}); every process compiles anew")
            chosen = None
    _cache_folder.append(chosen)
    _executables.append(Executables(None if chosen is None else chosen / "executables"))
    return chosen


def executables() -> Executables:
    """The process's :class:`Executables` (in the compilation cache's folder; memory only when it is off)."""
    use_compilation_cache()
    return _executables[0]


class NetworkDescriber:
    """Callable ``sample -> Description`` using the network's fine features and overlap scores."""

    def __init__(self, params: Any, cfg: Config, ladder=None):
        use_compilation_cache()
        self.params = jax.device_put(params)
        self.cfg = cfg
        self.ladder = ladder

    def outputs(self, sample: PairSample):
        return jax.device_get(self._device_outputs(sample)[0])

    def _calibrate_limits(self, sample: PairSample) -> None:
        """Empty ``data.neighbor_limits``: calibrated on ``sample``'s two clouds, once (module docstring)."""
        data = self.cfg.data
        limits = calibrate_neighbor_limits([sample], data)
        logger.info(f"[data] {self.cfg.name}: data.neighbor_limits is empty; calibrated on the first pair described "
                    f"(80th percentile of the neighbour counts of both clouds): {list(limits)}")
        self.cfg = self.cfg.replace(data=data.replace(neighbor_limits=limits))

    def _device_outputs(self, sample: PairSample, clouds: dict | None = None):
        if not self.cfg.data.neighbor_limits:
            self._calibrate_limits(sample)
        batch = jax.device_put(make_batch(sample, self.cfg.data, training=False, seed=0, epoch=0,
                                          ladder=self.ladder, clouds=clouds))
        return executables()("gmonet.apply", _apply, (self.params, batch), {"config": self.cfg.model}), batch

    def register_lgr(self, sample: PairSample, eval_cfg=None) -> tuple[Registration, float, float]:
        """Network + local-to-global registration on device for one pair: (registration, seconds of the network
        incl. the batch, seconds of LGR). ``eval_cfg``: the ``lgr_*`` settings (default: the describer's config),
        passed whole as ``LGRConfig.from_eval(eval_cfg)``; ``lgr_grouping`` picks the groups
        (``registration.device.register_lgr``); ``lgr_ot_alpha`` is a learned weight of imported GeoTransformer
        models, so it is always the describer's own (its checkpoint's)."""
        return self.register_lgr_chunk([sample], eval_cfg)[0]

    def register_lgr_chunk(self, samples: Sequence[PairSample], eval_cfg=None
                           ) -> list[tuple[Registration, float, float]]:
        """:meth:`register_lgr` of several pairs: every pair's network call first, then LGR on each, one after
        another. The results are those of :meth:`register_lgr`; the LGR seconds are LGR's own: the network
        releases its temporary memory after its outputs are ready (on XLA's CPU backend an unmap of ~170 MB on a
        runtime thread), which slows whatever runs next - here the next pair's network call.

        ``eval.rotation_search`` K > 1: each pair's source is turned by each of the K rotations of
        ``geometry.rotation_group(K)`` (about its centroid), the network and LGR run on every turned copy (the K
        network calls first), and the estimate with the most LGR inliers (a found one before one that is not;
        the untouched source on a tie) is kept, mapped back to the original source: its transform composed with
        the turn, its matches' source points turned back. The seconds are those of all K. The reference cloud's
        pyramid is built once per pair and shared by the K batches (``make_batch``'s ``clouds``)."""
        ev = with_learned_eval(eval_cfg or self.cfg.eval, self.cfg.eval)
        config = LGRConfig.from_eval(ev)
        if ev.rotation_search == 1:
            return [(lgr_registration(res, corr), d_s, l_s) for res, corr, d_s, l_s in self._lgr(samples, config)]
        turns = rotation_group(ev.rotation_search)
        done = []
        for sample in samples:
            turned = [turn_source(sample, r) for r in turns]
            tries = self._lgr([s for s, _ in turned], config, clouds={})
            best = max(range(len(tries)), key=lambda k: (bool(tries[k][0].ok), int(tries[k][0].num_inliers), -k))
            reg = _turned_back(lgr_registration(*tries[best][:2]), turned[best][1])
            done.append((reg, sum(t[2] for t in tries), sum(t[3] for t in tries)))
        return done

    def _lgr(self, samples: Sequence[PairSample], config: LGRConfig, clouds: dict | None = None
             ) -> list[tuple[Any, Any, float, float]]:
        """Every pair's network call, then LGR on each: (LGR result, correspondences (numpy), network seconds incl.
        the batch, LGR seconds) per pair; ``clouds`` as ``make_batch``'s (pairs that share a cloud)."""
        described = []
        for sample in samples:
            t0 = time.perf_counter()
            out, batch = self._device_outputs(sample, clouds)
            jax.block_until_ready(out)
            described.append((out, batch, time.perf_counter() - t0))
        estimated = []
        for out, batch, describe_s in described:
            t0 = time.perf_counter()
            res, corr = executables()("register_lgr", _register_lgr, (out, batch.patches, batch.lengths, config),
                                      {"fine_level": self.cfg.model.fine_level})
            res, corr = jax.device_get((res, corr))
            estimated.append((res, corr, describe_s, time.perf_counter() - t0))
        return estimated

    def __call__(self, sample: PairSample) -> Description:
        return outputs_description(self.outputs(sample))


def _turned_back(reg: Registration, turn: np.ndarray) -> Registration:
    """An estimate made on a source turned by the (4, 4) ``turn`` -> the same estimate of the original source."""
    back = np.linalg.inv(turn)
    src = reg.src_corr @ back[:3, :3].T + back[:3, 3]
    return reg._replace(ransac=reg.ransac._replace(transform=reg.ransac.transform @ turn), src_corr=src,
                        rivals=tuple(np.asarray(r) @ turn for r in reg.rivals))


def outputs_description(out) -> Description:
    """One pair's network outputs (``model.gmonet.Outputs``, on the host or the device) -> the
    :class:`Description` RANSAC reads: the fine level's real points, features and sampling scores."""
    parts = []
    for c in (0, 1):  # 0 = ref, 1 = src
        m = np.asarray(out.fine_mask[c])
        parts.append((np.asarray(out.fine_points[c])[m], np.asarray(out.fine_feats[c])[m],
                      np.asarray(out.fine_overlap[c])[m]))
    (rp, rf, ro), (sp, sf, so) = parts
    return network_description(rp, rf, ro, sp, sf, so)


@functools.lru_cache(maxsize=8)
def _expected_shapes(model_cfg) -> dict:
    return param_shapes(jax.eval_shape(lambda: gmonet.init_params(jax.random.PRNGKey(0), model_cfg)))


def check_params_match(params: Any, cfg: Config, source: str = "checkpoint") -> None:
    """Raise ValueError naming the first parameter whose shape differs from what ``cfg.model`` builds."""

    expected = _expected_shapes(cfg.model)
    got = param_shapes(params)
    missing = sorted(set(expected) - set(got))
    extra = sorted(set(got) - set(expected))
    if missing or extra:
        raise ValueError(f"{source} does not match preset {cfg.name!r}: missing parameters {missing[:5]}, "
                         f"unexpected parameters {extra[:5]}")
    for name, shape in expected.items():
        if got[name] != shape:
            raise ValueError(f"{source} does not match preset {cfg.name!r}: parameter {name!r} has shape "
                             f"{got[name]}, the config builds {shape}")


def from_checkpoint(path: str | Path, preset: Config | None = None) -> NetworkDescriber:
    """A describer from an orbax workdir/step folder or a ``.npz`` export; checks params against the config.

    ``preset``: when given, the checkpoint must match it (clear error naming the mismatching parameter);
    otherwise the config stored in the checkpoint is used.
    """

    params, cfg = load_params(path)
    cfg = preset or cfg
    check_params_match(params, cfg, source=str(path))
    return NetworkDescriber(params, cfg)


def make_describer(params: Any, cfg: Config) -> NetworkDescriber:
    """Provider factory for ``experiments.eval_3dmatch --provider`` (params, cfg) -> describe_fn."""
    check_params_match(params, cfg)
    return NetworkDescriber(params, cfg)
