"""Evaluation and registration: interest-point sampling, JAX feature matching, the Open3D RANSAC bridge, the
estimators chosen by name (``estimators``: RANSAC, LGR on the device - ``lgr``), benchmark metrics
(3DMatch/3DLoMatch gt.info RR, RRE, RTE, IR, FMR; KITTI RR) and the evaluation driver.

Open3D is imported lazily (only by ``ransac`` and ``fpfh``), so importing this package stays cheap.
"""

from gmonet_jax.registration.estimators import (
    ESTIMATORS,
    Description,
    Estimator,
    LGREstimator,
    RansacEstimator,
    make_estimator,
    register_description,
)
from gmonet_jax.registration.evaluate import EvalReport, evaluate, network_description
from gmonet_jax.registration.fpfh import FPFHDescriber, compute_fpfh
from gmonet_jax.registration.matching import feature_correspondences, nearest_neighbors
from gmonet_jax.registration.metrics import (
    GtInfoLookup,
    GtInfoMissingError,
    PairResult,
    correspondence_rmse,
    gt_info_error,
    inlier_ratio,
    is_consecutive,
    kitti_success,
    summarize,
)
from gmonet_jax.registration.ransac import (
    RansacResult,
    RansacSettings,
    alignment_fitness,
    ransac_correspondences,
    ransac_features,
    refine_icp,
)
from gmonet_jax.registration.sampling import interest_scores, matching_scores, sample_indices

__all__ = [
    "Description", "EvalReport", "evaluate", "network_description", "register_description", "ESTIMATORS",
    "Estimator", "LGREstimator", "RansacEstimator", "make_estimator", "FPFHDescriber",
    "compute_fpfh",
    "feature_correspondences", "nearest_neighbors", "GtInfoLookup", "GtInfoMissingError", "PairResult",
    "correspondence_rmse", "gt_info_error", "inlier_ratio", "is_consecutive", "kitti_success", "summarize",
    "RansacResult", "RansacSettings", "alignment_fitness", "ransac_correspondences", "ransac_features",
    "refine_icp", "interest_scores", "matching_scores", "sample_indices",
]
