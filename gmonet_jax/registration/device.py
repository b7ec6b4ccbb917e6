"""The on-device estimator behind ``--estimator lgr``: the network's outputs of one pair -> an LGR estimate,
with the groups chosen by ``eval.lgr_grouping`` (pure JAX; jit and vmap over pairs).

* ``"consistency"`` - :func:`registration.consistency.register_consistency` (GMONet's layout: seeded groups of
  length-consistent fine matches);
* ``"patches"`` - :func:`registration.lgr.register_outputs` (one group per superpoint match, Sinkhorn on the
  patches' cosine similarities);
* ``"reference"`` - :func:`registration.lgr.register_reference` (one group per superpoint match, the reference's
  own fine matching: learnable log-domain OT with dustbin, mutual top-k; imported GeoTransformer weights).
"""

from __future__ import annotations

import jax

from gmonet_jax.registration.consistency import register_consistency
from gmonet_jax.registration.lgr import LGRResult, register_outputs, register_reference

__all__ = ["register_lgr"]


def register_lgr(outputs, patches: jax.Array, lengths: jax.Array, fine_level: int, eval_cfg
                 ) -> tuple[LGRResult, object]:
    """(``LGRResult``, the correspondences: ``consistency.Correspondences`` or ``lgr.PatchCorrespondences``).

    outputs: ``model.gmonet.Outputs`` of the pair; patches (2, Nc, k), lengths (2, L): the batch's;
    eval_cfg: an ``EvalConfig`` (its ``lgr_*`` fields, read on the host: the sizes are static)."""
    ec = eval_cfg
    if ec.lgr_grouping == "consistency":
        return register_consistency(outputs, acceptance_radius=ec.lgr_acceptance_radius,
                                    num_candidates=ec.lgr_candidates, num_seeds=ec.lgr_seeds, pool=ec.lgr_pool,
                                    group_size=ec.lgr_group_size, num_refinements=ec.lgr_refinements,
                                    seed_by=ec.lgr_seed_by, degree_sample=ec.lgr_degree_sample,
                                    shortlist=ec.lgr_shortlist, seed_spacing=ec.lgr_seed_spacing,
                                    candidate_by=ec.lgr_candidate_by, match_to=ec.lgr_match_to,
                                    sample_seed=ec.lgr_sample_seed)
    if ec.lgr_grouping == "patches":
        return register_outputs(outputs, patches, lengths, fine_level, num_coarse=ec.lgr_num_coarse,
                                acceptance_radius=ec.lgr_acceptance_radius, temperature=ec.lgr_temperature,
                                iters=ec.lgr_sinkhorn_iters, num_refinements=ec.lgr_refinements)
    if ec.lgr_grouping == "reference":
        return register_reference(outputs, patches, lengths, fine_level, ec.lgr_ot_alpha, num_coarse=ec.lgr_num_coarse,
                                  topk=ec.lgr_topk, threshold=ec.lgr_confidence, mutual=ec.lgr_mutual,
                                  iters=ec.lgr_ot_iters, acceptance_radius=ec.lgr_acceptance_radius,
                                  num_refinements=ec.lgr_refinements)
    raise ValueError(f"eval.lgr_grouping must be 'consistency', 'patches' or 'reference', got {ec.lgr_grouping!r}")
