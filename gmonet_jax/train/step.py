"""The training step: TrainState, the optimizer, the losses of a pair and a batch, the jitted train and eval step.

One step (paper Sec. III-G, IV-A)::

    batch (B pairs, fixed budget) -> model.apply (vmapped over pairs)
      -> PGMO on superpoints (mass s from GT patch overlaps)  -> L_cpgm
      -> mini-batch FGMO on K subsets of m GT correspondences  -> L_mbm
      -> circle loss on superpoint features -> L_coc ; fine overlap BCE -> L_o
      (-> with loss.use_fine_circle, the fine circle loss on GT correspondences -> L_c: the ablation's baseline)
      -> total = lambda_c (L_coc + L_cpgm) + lambda_f (L_mbm + L_o) -> clipped Adam update

The step is pure: ``train_step(state, batch) -> (state, metrics)``, compiled once per padding budget. A
non-finite loss or gradient skips the update (params and optimizer state unchanged) and increments
``state.bad_steps``; the host loop (:mod:`gmonet_jax.train.loop`) stops after ``TrainConfig.max_bad_steps`` in a
row.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from gmonet_jax import losses
from gmonet_jax.config import Config, TrainConfig
from gmonet_jax.model import gmonet
from gmonet_jax.solvers import fgmo, pgmo
from gmonet_jax.solvers.costs import Side


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs on the device side (checkpointed whole by orbax)."""

    step: jax.Array  # () int32, optimizer steps taken (skipped steps included)
    params: Any
    opt_state: Any
    rng: jax.Array  # (2,) uint32 base key; step keys are fold_in(rng, step)
    bad_steps: jax.Array  # () int32, consecutive non-finite steps


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """Clipped Adam (``cfg.optimizer = "sgd"``: SGD with heavy-ball momentum) with L2 weight decay, both with
    PyTorch's semantics, and per-epoch exponential learning-rate decay."""
    schedule = optax.exponential_decay(
        init_value=cfg.learning_rate,
        transition_steps=max(1, steps_per_epoch * cfg.lr_decay_epochs),
        decay_rate=cfg.lr_decay,
        staircase=True,
    )
    parts = []
    if cfg.grad_clip and cfg.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip))
    if cfg.weight_decay:
        parts.append(optax.add_decayed_weights(cfg.weight_decay))
    if cfg.optimizer == "sgd":  # PyTorch SGD: heavy-ball momentum on the (decayed) gradient
        parts.append(optax.trace(decay=cfg.momentum))
    else:
        parts.append(optax.scale_by_adam(b1=cfg.adam_b1, b2=cfg.adam_b2))
    parts.append(optax.scale_by_learning_rate(schedule))
    return optax.chain(*parts)


def at_step(state: TrainState, step: int) -> TrainState:
    """``state`` placed at optimizer step ``step``: the train step's counter (its solver keys and the L_cpgm /
    L_mbm warm-ups) and the learning-rate schedule's count; the optimizer's moments, and Adam's bias-correction
    count with them, are left as they are. A warm start (:class:`RunOptions` ``init_step``) continues a run's
    schedule from exported weights with this."""
    def placed(s):
        if isinstance(s, optax.ScaleByScheduleState):
            return s._replace(count=jnp.asarray(step, s.count.dtype))
        return s

    opt_state = jax.tree.map(placed, state.opt_state, is_leaf=lambda s: isinstance(s, optax.ScaleByScheduleState))
    return state.replace(step=jnp.asarray(step, jnp.int32), opt_state=opt_state)


def init_state(cfg: Config, example_batch, tx: optax.GradientTransformation, seed: int | None = None) -> TrainState:
    """Fresh TrainState from an example (single-pair, unbatched) Batch."""
    seed = cfg.train.seed if seed is None else seed
    key = jax.random.PRNGKey(seed)
    init_key, rng = jax.random.split(key)
    params = gmonet.init(init_key, jax.tree.map(jnp.asarray, example_batch), cfg.model)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params), rng=rng,
                      bad_steps=jnp.zeros((), jnp.int32))


class PairMetrics(NamedTuple):
    """Per-pair scalars reported by the step (means over the batch on the host)."""

    loss: jax.Array
    circle: jax.Array
    pgm: jax.Array
    mbm: jax.Array
    overlap: jax.Array
    fine_circle: jax.Array
    circle_count: jax.Array
    pgm_count: jax.Array
    mbm_count: jax.Array
    overlap_count: jax.Array
    fine_circle_count: jax.Array
    coarse_precision: jax.Array
    pgmo_mass: jax.Array
    pgmo_row_error: jax.Array


def pgm_terms(out: gmonet.Outputs, batch, mass: jax.Array, cfg: Config) -> tuple[jax.Array, jax.Array, jax.Array]:
    """PGMO on the pair's superpoints and L_cpgm: (loss, labelled superpoints, PGMO's row-marginal error).
    ``mass``: the transported mass s (:func:`losses.transported_mass`; no gradient flows into it)."""
    lc = cfg.loss
    cref, csrc = out.coarse_mask[0], out.coarse_mask[1]
    sides = [Side(out.coarse_feats[i], out.coarse_points[i], out.coarse_overlap[i], out.coarse_mask[i])
             for i in (0, 1)]
    sol = pgmo.pgmo_from_features(*sides, jax.lax.stop_gradient(mass), cfg.pgmo)
    lab_r, lab_s = losses.superpoint_match_labels(batch.patch_overlap, cref, csrc, lc.circle_pos_threshold)
    value, count = losses.partial_matching_loss(sol.row_scores, sol.col_scores, lab_r, lab_s, cref, csrc)
    return value, jnp.asarray(count, jnp.int32), jnp.asarray(sol.row_error, jnp.float32)


def mbm_terms(out: gmonet.Outputs, batch, key: jax.Array, cfg: Config) -> tuple[jax.Array, jax.Array]:
    """Mini-batch FGMO on K subsets of the pair's GT correspondences and L_mbm: (loss, counted subsets)."""
    fo = fgmo.fgmo_minibatch(key, Side(out.fine_feats[0], out.fine_points[0]),
                             Side(out.fine_feats[1], out.fine_points[1]), batch.corr, batch.corr_mask, cfg.fgmo)
    value, count = losses.minibatch_matching_loss(fo.plans, fo.subset_valid, fo.node_mask)
    return value, jnp.asarray(count, jnp.int32)


def fine_circle_terms(out: gmonet.Outputs, batch, key: jax.Array, cfg: Config) -> tuple[jax.Array, jax.Array]:
    """The fine circle loss L_c on the pair's GT correspondences (``loss.use_fine_circle``): (loss, anchors)."""
    src_in_ref = out.fine_points[1] @ batch.transform[:3, :3].T + batch.transform[:3, 3]
    value, count = losses.fine_circle_loss(key, out.fine_feats[0], out.fine_feats[1], out.fine_points[0],
                                           src_in_ref, batch.corr, batch.corr_mask, cfg.loss)
    return value, jnp.asarray(count, jnp.int32)


def dense_terms(out: gmonet.Outputs, batch, key: jax.Array, cfg: Config):
    """The losses without a solver: (circle loss, its count, fine overlap BCE, its count, coarse precision)."""
    cref, csrc = out.coarse_mask[0], out.coarse_mask[1]
    src_in_ref = out.coarse_points[1] @ batch.transform[:3, :3].T + batch.transform[:3, 3]
    circle, circle_n = losses.overlap_aware_circle_loss(
        out.coarse_feats[0], out.coarse_feats[1], batch.patch_overlap, cref, csrc, cfg.loss,
        ref_points=out.coarse_points[0], src_points_in_ref=src_in_ref, key=key)
    ov, ov_n = losses.overlap_loss(out.fine_overlap_logits, batch.fine_overlap, out.fine_mask)
    prec, _ = losses.coarse_matching_precision(
        out.coarse_feats[0], out.coarse_feats[1], batch.patch_overlap, cref, csrc)
    return circle, circle_n, ov, ov_n, prec


def pair_loss(params, batch, key: jax.Array, cfg: Config, step: jax.Array | None = None
              ) -> tuple[jax.Array, PairMetrics]:
    """All GMONet losses for one (unbatched) pair. Solvers run only for the terms that are switched on, and
    (``step`` given) only once their warm-up (``loss.pgm_warmup_steps``, ``mbm_warmup_steps``) has passed; without
    ``step`` (validation) the graph-matching terms have their plateau weights (``loss.pgm_weight``, ``mbm_weight``)."""
    return outputs_loss(gmonet.apply(params, batch, cfg.model), batch, key, cfg, step)


def outputs_loss(out: gmonet.Outputs, batch, key: jax.Array, cfg: Config, step: jax.Array | None = None
                 ) -> tuple[jax.Array, PairMetrics]:
    """:func:`pair_loss` from the network's outputs ``out``."""
    lc = cfg.loss
    zero = jnp.zeros((), jnp.float32)
    izero = jnp.zeros((), jnp.int32)
    # FGMO's subsets keep ``key`` itself
    circle, circle_n, ov, ov_n, prec = dense_terms(out, batch, jax.random.fold_in(key, 1), cfg)
    mass = losses.transported_mass(batch.patch_overlap, out.coarse_mask[0], out.coarse_mask[1],
                                   lc.circle_pos_threshold)
    weights = {t: jnp.asarray(getattr(lc, f"{t}_weight"), jnp.float32) if step is None
               else losses.term_weight(step, t, lc) for t in ("pgm", "mbm")}

    def when_weighted(term, compute, empty):
        # while a term's weight is 0 (its warm-up) its solver is skipped: ``step`` is one scalar for the whole
        # batch, so under the batch's vmap this stays a real branch
        if step is None or not losses.is_scheduled(term, lc):
            return compute()
        return jax.lax.cond(weights[term] > 0, compute, lambda: empty)

    nothing = (zero, izero, zero)
    pgm, pgm_n, row_err = (when_weighted("pgm", lambda: pgm_terms(out, batch, mass, cfg), nothing)
                           if lc.use_pgm else nothing)
    mbm, mbm_n = (when_weighted("mbm", lambda: mbm_terms(out, batch, key, cfg), (zero, izero))
                  if lc.use_mbm else (zero, izero))
    fc, fc_n = (fine_circle_terms(out, batch, jax.random.fold_in(key, 2), cfg) if lc.use_fine_circle
                else (zero, izero))
    total = losses.combine(circle, pgm, mbm, ov, lc, weights["pgm"], weights["mbm"], fc)
    metrics = PairMetrics(
        loss=total, circle=circle, pgm=pgm, mbm=mbm, overlap=ov, fine_circle=fc,
        circle_count=jnp.asarray(circle_n, jnp.int32), pgm_count=jnp.asarray(pgm_n, jnp.int32),
        mbm_count=jnp.asarray(mbm_n, jnp.int32), overlap_count=jnp.asarray(ov_n, jnp.int32),
        fine_circle_count=fc_n,
        coarse_precision=prec, pgmo_mass=mass, pgmo_row_error=jnp.asarray(row_err, jnp.float32))
    return total, metrics


def batch_loss(params, batch, key, cfg: Config, step: jax.Array | None = None) -> tuple[jax.Array, PairMetrics]:
    """Mean loss over the leading pair axis B of ``batch`` (vmap of :func:`pair_loss`; ``step`` as there)."""
    num = batch.lengths.shape[0]
    keys = jax.random.split(key, num)
    one = lambda p, b, k: pair_loss(p, b, k, cfg, step)
    totals, metrics = jax.vmap(one, in_axes=(None, 0, 0))(params, batch, keys)
    return jnp.mean(totals), metrics


def _tree_all_finite(tree) -> jax.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.array(True)


def _train_step(state: TrainState, batch, cfg: Config, steps_per_epoch: int):
    tx = make_optimizer(cfg.train, steps_per_epoch)
    key = jax.random.fold_in(state.rng, state.step)
    (loss, metrics), grads = jax.value_and_grad(batch_loss, has_aux=True)(state.params, batch, key, cfg,
                                                                          state.step)
    finite = jnp.isfinite(loss) & _tree_all_finite(grads)
    # Zero non-finite grads before the update so the (discarded) branch cannot poison anything.
    safe_grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
    updates, new_opt = tx.update(safe_grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
    new_state = TrainState(
        step=state.step + 1,
        params=keep(new_params, state.params),
        opt_state=keep(new_opt, state.opt_state),
        rng=state.rng,
        bad_steps=jnp.where(finite, 0, state.bad_steps + 1),
    )
    extra = {"grad_norm": optax.tree.norm(grads), "finite": finite, "batch_loss": loss}
    return new_state, (metrics, extra)


#: ``train_step(state, batch, cfg, steps_per_epoch) -> (state, (PairMetrics, extra))``; jitted once per
#: (config, batch budget); donates ``state``. ``batch`` has a leading pair axis B. PairMetrics leaves are (B,);
#: ``extra`` holds the scalars ``grad_norm``, ``finite`` (False: the update was skipped) and ``batch_loss``.
train_step = jax.jit(_train_step, static_argnames=("cfg", "steps_per_epoch"), donate_argnums=0)


def _eval_step(params, batch, key, cfg: Config) -> PairMetrics:
    return batch_loss(params, batch, key, cfg)[1]


#: ``eval_step(params, batch, key, cfg) -> PairMetrics`` with (B,) leaves (losses + coarse precision).
eval_step = jax.jit(_eval_step, static_argnames=("cfg",))
