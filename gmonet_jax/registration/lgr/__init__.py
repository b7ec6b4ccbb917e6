"""Local-to-global registration (LGR) on the device, pure JAX (jit, vmap over pairs): ``--estimator lgr``.

* ``core.py`` - :func:`lgr`: one Kabsch hypothesis per group of correspondences, scored on all of them, the best
  refined (:class:`LGRResult`); :func:`weighted_kabsch`.
* ``config.py`` - :class:`LGRConfig`, the settings of every grouping (``LGRConfig.from_eval(cfg.eval)``).
* one module per grouping (``eval.lgr_grouping``), each with its ``register_<grouping>(outputs, ..., config)``:
  ``consistency.py`` (seeded groups of length-consistent fine matches; the default), ``patches.py`` (one group per
  superpoint match, entropic OT inside the two patches), ``reference.py`` (one group per superpoint match, the
  reference layout's own fine matching: learnable OT with dustbin, mutual top-k).

``registration.device.register_lgr`` picks the grouping; ``registration.estimators.LGREstimator`` is the
estimator the harness and ``gmonet_jax.register`` run.
"""

from gmonet_jax.registration.lgr.config import GROUPINGS, LGRConfig
from gmonet_jax.registration.lgr.consistency import Correspondences, register_consistency
from gmonet_jax.registration.lgr.core import LGRResult, lgr, squared_residuals, to_transform, weighted_kabsch
from gmonet_jax.registration.lgr.patches import (
    PatchCorrespondences,
    coarse_matches,
    patch_correspondences,
    register_patches,
)
from gmonet_jax.registration.lgr.reference import (
    PatchMatching,
    log_optimal_transport,
    reference_patch_matching,
    register_reference,
    topk_correspondences,
)

__all__ = ["GROUPINGS", "Correspondences", "LGRConfig", "LGRResult", "PatchCorrespondences", "PatchMatching",
           "coarse_matches", "lgr", "log_optimal_transport", "patch_correspondences", "reference_patch_matching",
           "register_consistency", "register_patches", "register_reference", "squared_residuals", "to_transform",
           "topk_correspondences", "weighted_kabsch"]
