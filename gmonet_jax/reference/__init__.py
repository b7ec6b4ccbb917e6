"""GeoTransformer (the PyTorch reference implementation) in our terms, and our network checked against it.

* :mod:`~gmonet_jax.reference.weights` - its ``state_dict`` as our ``(Config, params)``: :func:`import_state_dict`,
  :func:`config_from_state_dict`, :func:`check_state_dict_shapes`; :func:`synthetic_state_dict` the other way.
* :mod:`~gmonet_jax.reference.pyramid` - its stack-mode pyramid as our ``Batch`` (:func:`batch_from_stacked`) and
  our pyramid against it (:func:`compare_pyramid`).
* :mod:`~gmonet_jax.reference.folder` - a reference folder's files and our config for its ``meta.json``
  (:func:`preset_from_meta`).
* :mod:`~gmonet_jax.reference.overlaps` - the GT superpoint-patch overlaps in its float32 arithmetic.
* :mod:`~gmonet_jax.reference.parity` - the block-by-block comparison on a reference folder (:func:`compare_folder`,
  what ``experiments.compare_reference`` reports) and its fine matching (:func:`compare_fine_matching`).

Its checkpoint files are read without torch by :mod:`gmonet_jax.torch_checkpoint`.
"""

from gmonet_jax.reference.folder import preset_from_meta
from gmonet_jax.reference.overlaps import patch_overlaps_reference_arithmetic
from gmonet_jax.reference.parity import coarse_matching, compare_fine_matching, compare_folder, reference_embedding
from gmonet_jax.reference.pyramid import (
    batch_from_stacked,
    compare_pyramid,
    network_batch,
    row_permutation,
    stacked_rows,
)
from gmonet_jax.reference.weights import (
    UNUSED_REASONS,
    ImportReport,
    check_state_dict_shapes,
    config_from_state_dict,
    import_state_dict,
    synthetic_state_dict,
)

__all__ = ["UNUSED_REASONS", "ImportReport", "batch_from_stacked", "check_state_dict_shapes", "coarse_matching",
           "compare_fine_matching", "compare_folder", "compare_pyramid", "config_from_state_dict", "import_state_dict",
           "network_batch", "patch_overlaps_reference_arithmetic", "preset_from_meta", "reference_embedding",
           "row_permutation", "stacked_rows", "synthetic_state_dict"]
