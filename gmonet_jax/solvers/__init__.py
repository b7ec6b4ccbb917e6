"""Graph-matching optimizers of GMONet (paper Sec. III-D PGMO, Sec. III-F mini-batch FGMO).

Layout (ott-jax style: problem -> solver -> NamedTuple output):

* :mod:`~gmonet_jax.solvers.core` - the shared skeleton: the log-domain scaling loop, the epsilon schedule, the
  feasibility repair and the front-end factory that gives each solver its validated, jitted ``solve`` /
  ``solve_batch``.
* :mod:`~gmonet_jax.solvers.costs` - affinity matrices C^P, C^Q, C^PQ from features / points / overlap.
* :mod:`~gmonet_jax.solvers.pgmo` - partial fused Gromov-Wasserstein by an inexact proximal point method.
* :mod:`~gmonet_jax.solvers.fgmo` - full graph matching by a proximal entropic continuation + mini-batch driver.
* :mod:`~gmonet_jax.solvers.sinkhorn` - entropic OT on C^PQ alone (baseline).

Batched solving: ``pgmo.solve_batch`` / ``fgmo.solve_batch``; on a multi-core CPU call :func:`use_cpu_cores`
right after ``import jax`` so that ``method="split"`` can put one chunk on each core.

Training-step entry points: :func:`pgmo_from_features` and :func:`fgmo_minibatch`.
"""

from gmonet_jax.solvers import core, costs, fgmo, pgmo, sinkhorn
from gmonet_jax.solvers._common import resolve_batch_method, use_cpu_cores
from gmonet_jax.solvers.costs import Side, inter_affinity, intra_affinity, pairwise_distance
from gmonet_jax.solvers.fgmo import (
    FGMOMiniBatch,
    FGMOOutput,
    FGMOProblem,
    average_plan,
    fgmo_minibatch,
    fgmo_objective,
    fgmo_problem,
    fgmo_solve,
)
from gmonet_jax.solvers.pgmo import (
    PGMOOutput,
    PGMOProblem,
    pgmo_from_features,
    pgmo_objective,
    pgmo_problem,
    pgmo_solve,
)
from gmonet_jax.solvers.sinkhorn import SinkhornOutput

__all__ = [
    "core",
    "costs",
    "pgmo",
    "fgmo",
    "sinkhorn",
    "Side",
    "pairwise_distance",
    "intra_affinity",
    "inter_affinity",
    "PGMOProblem",
    "PGMOOutput",
    "pgmo_problem",
    "pgmo_solve",
    "pgmo_objective",
    "pgmo_from_features",
    "FGMOProblem",
    "FGMOOutput",
    "FGMOMiniBatch",
    "fgmo_problem",
    "fgmo_solve",
    "fgmo_objective",
    "fgmo_minibatch",
    "average_plan",
    "SinkhornOutput",
    "use_cpu_cores",
    "resolve_batch_method",
]
