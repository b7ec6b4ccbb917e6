"""The training step cut into its stages, each compiled alone, for a per-stage profile (``bench_train --stages``).

A stage is a pure function of the outputs of the stages before it, split into the float arrays it
differentiates (``diff``: its parameters and the activations it reads) and the rest (``const``: the batch, masks,
keys). Each stage gives two compiled calls on one pair (no batch axis): ``forward(diff, const)`` and
``forward_backward(diff, const)`` - the forward and the VJP with cotangent ones on every float output, i.e. the
stage's share of ``jax.value_and_grad`` in the train step. The solvers' stages run whether or not their loss
term's warm-up has passed (the step skips them by ``lax.cond`` while the weight is 0).

What the split cannot show: XLA fuses across stage boundaries in the whole step (and vmaps it over the batch), so
the sum of the stages differs from the step; ``bench_train`` prints both.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import optax

from gmonet_jax import losses
from gmonet_jax.config import Config
from gmonet_jax.model import attention, backbone, gmonet
from gmonet_jax.train.step import dense_terms, mbm_terms, pgm_terms


@dataclass(frozen=True)
class Stage:
    """One stage: ``fn(diff, const)`` -> any pytree (its float leaves are the differentiated outputs)."""

    name: str
    fn: Callable[[Any, Any], Any]
    diff: Any
    const: Any
    differentiable: bool = True

    @functools.cached_property
    def _compiled(self) -> Callable[[Any, Any], Any]:
        return jax.jit(self.fn)

    def outputs(self) -> Any:
        """The stage's outputs (the next stages' inputs), by the same compiled call :meth:`forward` times."""
        return self._compiled(self.diff, self.const)

    def forward(self) -> Callable[[], Any]:
        """The compiled forward on this stage's inputs (a call with no arguments) -> its float outputs."""
        return lambda: _floats(self.outputs())

    def forward_backward(self) -> Callable[[], Any]:
        """The compiled forward and VJP (cotangent ones on every float output), gradients of ``diff``."""
        f = jax.jit(self._forward_vjp)
        return lambda: f(self.diff, self.const)

    def _forward_vjp(self, d, c):
        out, pull = jax.vjp(lambda x: _floats(self.fn(x, c)), d)
        return pull(jax.tree.map(jnp.ones_like, out))[0]

    def backward_temp_bytes(self) -> int:
        """The temporary buffers (bytes, XLA's memory analysis) of this stage's forward + VJP compiled alone."""
        mem = jax.jit(self._forward_vjp).lower(self.diff, self.const).compile().memory_analysis()
        return int(getattr(mem, "temp_size_in_bytes", 0) or 0) if mem is not None else 0


def _floats(tree) -> list[jax.Array]:
    """The float leaves of ``tree`` (the outputs a stage's VJP takes a cotangent for)."""
    return [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]


def _split_outputs(out: gmonet.Outputs) -> tuple[dict, dict]:
    """(float fields, other fields) of the network's outputs, each a dict by field name."""
    fields = out._asdict()
    floats = {k: v for k, v in fields.items() if jnp.issubdtype(v.dtype, jnp.floating)}
    return floats, {k: v for k, v in fields.items() if k not in floats}


def _join_outputs(floats: dict, others: dict) -> gmonet.Outputs:
    return gmonet.Outputs(**floats, **others)


def train_stages(cfg: Config, params: dict, batch, key: jax.Array, grads_like: Any | None = None,
                 tx: optax.GradientTransformation | None = None) -> list[Stage]:
    """The stages of one pair's train step, in order, on that pair's (unbatched) ``batch``: the encoder, the
    geometric transformer, the overlap heads and decoder, the losses without a solver (circle, overlap BCE,
    coarse precision), PGMO + L_cpgm, mini-batch FGMO + L_mbm, and (``tx`` given) the optimizer's update of
    ``params`` by gradients shaped like them. Each stage's inputs are the previous stages' outputs, computed
    here once."""
    mc = cfg.model
    cl = mc.num_stages - 1
    enc = Stage("encoder (KPConv)", lambda p, b: backbone.encoder(p, b, mc), params["encoder"], batch)
    skips = enc.outputs()
    tr = Stage("geometric transformer",
               lambda d, c: attention.transformer(d[0], c[0], d[1], c[1], mc),
               (params["transformer"], skips[cl]), (batch.points[cl], batch.lengths[:, cl]))
    coarse = tr.outputs()
    rest = {k: v for k, v in params.items() if k not in ("encoder", "transformer")}
    dec = Stage("overlap heads + decoder",
                lambda d, b: gmonet.decode(d[0], b, d[1], d[2], mc), (rest, coarse, skips), batch)
    out = dec.outputs()
    floats, others = _split_outputs(out)
    mass = losses.transported_mass(batch.patch_overlap, out.coarse_mask[0], out.coarse_mask[1],
                                   cfg.loss.circle_pos_threshold)
    stages = [
        enc, tr, dec,
        Stage("circle + overlap losses", lambda d, c: dense_terms(_join_outputs(d, c[0]), c[1], c[2], cfg),
              floats, (others, batch, jax.random.fold_in(key, 1))),
        Stage("PGMO + L_cpgm", lambda d, c: pgm_terms(_join_outputs(d, c[0]), c[1], c[2], cfg),
              floats, (others, batch, mass)),
        Stage("FGMO + L_mbm", lambda d, c: mbm_terms(_join_outputs(d, c[0]), c[1], c[2], cfg),
              floats, (others, batch, key)),
    ]
    if tx is not None:
        grads = params if grads_like is None else grads_like

        def update(p, c):
            g, opt_state = c
            updates, new_opt = tx.update(g, opt_state, p)
            return optax.apply_updates(p, updates), new_opt

        stages.append(Stage("optimizer (clip + Adam)", update, params, (grads, tx.init(params)),
                            differentiable=False))
    return stages
