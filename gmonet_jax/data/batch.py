"""The fixed-shape containers that cross the host -> device boundary.

``PairSample`` is what a source yields (host, variable sizes). ``Batch`` is what the jitted step sees: every
array padded to a budget from a fixed ladder, so the step compiles a bounded number of times.

Conventions (the contract between ``data`` and ``model`` / ``losses`` / ``solvers``):

* Cloud axis: index 0 is the **reference** cloud (the reference implementations stack ``cat([ref, src])``),
  index 1 is the **source** cloud. ``transform`` maps src -> ref.
* Both clouds of a pair are padded to the same budget per level, so per-level arrays carry a leading cloud
  axis of size 2 and the backbone can ``vmap`` over it (GroupNorm statistics are taken over both clouds
  together, as in the reference).
* Padded rows of ``points`` are zeros. Neighbour-type index arrays are padded with the **shadow index**
  ``lengths[c, l]`` of the level they index into (the number of real points). Validity is always computed
  from indices (``idx < length``), never from coordinates or feature values.
* Levels: 0 = input voxel grid, ``fine_level`` (1 for 3DMatch) carries the fine features, the last level
  carries the superpoints.
* A batch of ``B`` pairs stacks every field with a leading axis ``B`` (the data-parallel axis).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class PairSample(NamedTuple):
    """One registration pair on the host (variable sizes).

    src: (N, 3) float32 source points (own frame).
    ref: (M, 3) float32 reference points (own frame).
    transform: (4, 4) float64, maps src into the ref frame.
    meta: dict with at least ``scene`` (str), ``src_id``, ``ref_id`` (int), ``overlap`` (float or NaN),
      ``benchmark`` (str, "" if none), ``index`` (int, position in the source).
    """

    src: np.ndarray
    ref: np.ndarray
    transform: np.ndarray
    meta: dict[str, Any]


class Batch(NamedTuple):
    """Fixed-shape inputs and labels for one pair (add a leading ``B`` axis for a batch).

    Shapes use ``N_l`` = point budget of level l (same for both clouds), ``K_l`` = neighbour limit of level l,
    ``L`` = number of levels, ``Nf = N_{fine_level}``, ``Nc = N_{L-1}`` (superpoints), ``k`` = patch size,
    ``C`` = correspondence budget.

    Pyramid (inputs):
      points:      tuple of L arrays (2, N_l, 3) float32; padded rows are 0.
      lengths:     (2, L) int32, real point count per cloud and level.
      neighbors:   tuple of L arrays (2, N_l, K_l) int32, the K_l nearest radius neighbours inside level l;
                   column 0 is the nearest (the point itself), the other columns are in no particular order
                   (``data.pyramid.build_pyramid(sort=True)`` sorts them); shadow index = lengths[c, l].
      subsampling: tuple of L-1 arrays (2, N_{l+1}, K_l) int32, level-(l+1) queries into level-l support
                   (radius r_l, same ordering rule); shadow = lengths[c, l].
      upsampling:  tuple of L-1 arrays (2, N_l, K_up) int32, level-l queries into level-(l+1) support
                   (radius 2 r_l); column 0 is the nearest; K_up = DataConfig.upsampling_limit (default 1);
                   shadow = lengths[c, l+1].
    Ground truth (labels, computed under ``transform``):
      transform:     (4, 4) float32, src -> ref.
      fine_overlap:  (2, Nf) float32 in {0, 1}: fine point has a partner in the other cloud within
                     ``overlap_radius``; 0 on padding.
      patches:       (2, Nc, k) int32 indices into the fine level (each superpoint's nearest assigned fine
                     points); shadow = lengths[c, fine_level].
      patch_overlap: (Nc, Nc) float32 GT overlap ratio between ref superpoint i (rows) and src superpoint j
                     (columns); 0 for pairs whose patches cannot touch and on padding.
      corr:          (C, 2) int32 GT fine correspondences (ref fine index, src fine index) within
                     ``matching_radius``; padded rows are (lengths[0, fine], lengths[1, fine]).
      corr_mask:     (C,) bool, real correspondence rows.
    """

    points: tuple[np.ndarray, ...]
    lengths: np.ndarray
    neighbors: tuple[np.ndarray, ...]
    subsampling: tuple[np.ndarray, ...]
    upsampling: tuple[np.ndarray, ...]
    transform: np.ndarray
    fine_overlap: np.ndarray
    patches: np.ndarray
    patch_overlap: np.ndarray
    corr: np.ndarray
    corr_mask: np.ndarray

    @property
    def num_levels(self) -> int:
        return len(self.points)

    def budget(self) -> tuple[int, ...]:
        """The static shape signature (what one jit compilation is keyed on, up to the batch axis)."""
        return tuple(p.shape[-2] for p in self.points) + (self.patch_overlap.shape[-1], self.corr.shape[-2])
