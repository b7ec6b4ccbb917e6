"""The settings of the on-device LGR estimator, one object for every grouping.

:class:`LGRConfig` holds ``EvalConfig``'s ``lgr_*`` fields under their names without the prefix (``lgr_seeds``
-> ``seeds``), built in one place, :meth:`LGRConfig.from_eval`; the fields stay in ``EvalConfig``, so configs and
checkpoints keep their format, and the defaults have one home there. ``lgr_chunk`` is not one: it is how the
harness hands pairs over (``registration.estimators.LGREstimator``), and no estimate depends on it.

It is a pytree: sizes, counts, flags and names are static fields (a change compiles anew), the four distances and
scores - ``acceptance_radius``, ``temperature``, ``ot_alpha``, ``confidence`` - are its leaves, traced as they
always were (one compiled estimator serves every radius, and ``ot_alpha`` is a learned weight).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import flax.struct

__all__ = ["GROUPINGS", "LGRConfig"]

#: the values of ``grouping``: which module makes LGR's groups (``lgr.consistency``, ``lgr.patches``,
#: ``lgr.reference``)
GROUPINGS = ("consistency", "patches", "reference")

_static = partial(flax.struct.field, pytree_node=False)


@flax.struct.dataclass
class LGRConfig:
    """LGR's settings (the meaning of each field: ``EvalConfig.lgr_<field>`` in ``gmonet_jax/config/sections.py``).

    Which grouping reads which: ``consistency`` - candidates, candidate_by, match_to, sample_seed, seeds,
    degree_sample, shortlist, seed_spacing, pool, group_size, seed_by; ``patches`` - num_coarse, temperature,
    sinkhorn_iters; ``reference`` - num_coarse, ot_alpha, ot_iters, topk, confidence, mutual; every one -
    grouping, acceptance_radius, refinements.
    """

    grouping: str = _static()
    candidates: int = _static()
    candidate_by: str = _static()
    match_to: str = _static()
    sample_seed: int = _static()
    seeds: int = _static()
    degree_sample: int = _static()
    shortlist: int = _static()
    seed_spacing: float = _static()  # static: 0 turns the seeds' spreading off, a branch taken while tracing
    pool: int = _static()
    group_size: int = _static()
    seed_by: str = _static()
    num_coarse: int = _static()
    acceptance_radius: float  # a leaf: traced
    temperature: float  # a leaf: traced
    sinkhorn_iters: int = _static()
    refinements: int = _static()
    ot_alpha: float  # a leaf: traced
    ot_iters: int = _static()
    topk: int = _static()
    confidence: float  # a leaf: traced
    mutual: bool = _static()

    @classmethod
    def from_eval(cls, eval_cfg) -> LGRConfig:
        """The ``lgr_*`` settings of an ``EvalConfig`` (every field of this class is ``lgr_<field>`` there)."""
        return cls(**{f.name: getattr(eval_cfg, f"lgr_{f.name}") for f in dataclasses.fields(cls)})
