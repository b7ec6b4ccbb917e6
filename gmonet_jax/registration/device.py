"""The on-device estimator behind ``--estimator lgr``: the network's outputs of one pair -> an LGR estimate,
with the groups chosen by ``LGRConfig.grouping`` (``eval.lgr_grouping``; pure JAX; jit and vmap over pairs).

* ``"consistency"`` - :func:`registration.lgr.consistency.register_consistency` (GMONet's layout: seeded groups of
  length-consistent fine matches);
* ``"patches"`` - :func:`registration.lgr.patches.register_patches` (one group per superpoint match, Sinkhorn on
  the patches' cosine similarities);
* ``"reference"`` - :func:`registration.lgr.reference.register_reference` (one group per superpoint match, the
  reference's own fine matching: learnable log-domain OT with dustbin, mutual top-k; imported GeoTransformer
  weights).
"""

from __future__ import annotations

import jax

from gmonet_jax.registration.lgr.config import LGRConfig
from gmonet_jax.registration.lgr.consistency import register_consistency
from gmonet_jax.registration.lgr.core import LGRResult
from gmonet_jax.registration.lgr.patches import register_patches
from gmonet_jax.registration.lgr.reference import register_reference

__all__ = ["register_lgr"]


def register_lgr(outputs, patches: jax.Array, lengths: jax.Array, fine_level: int, config: LGRConfig
                 ) -> tuple[LGRResult, object]:
    """(``LGRResult``, the correspondences: ``lgr.consistency.Correspondences`` or
    ``lgr.patches.PatchCorrespondences``).

    outputs: ``model.gmonet.Outputs`` of the pair; patches (2, Nc, k), lengths (2, L): the batch's;
    config: the settings (``LGRConfig.from_eval(eval_cfg)``), passed whole to the grouping."""
    if config.grouping == "consistency":
        return register_consistency(outputs, config)
    if config.grouping == "patches":
        return register_patches(outputs, patches, lengths, fine_level, config)
    if config.grouping == "reference":
        return register_reference(outputs, patches, lengths, fine_level, config)
    raise ValueError(f"eval.lgr_grouping must be 'consistency', 'patches' or 'reference', got {config.grouping!r}")
