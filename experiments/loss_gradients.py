"""Gradient balance of GMONet's four loss terms: per-term gradient norms and their alignment with the circle loss.

    python -m experiments.loss_gradients                                   # cpu_demo, synthetic pairs
    python -m experiments.loss_gradients --pgmo-eps 0.03,0.3,1 --fgmo-eps 0.1,1 --json grads.json
    python -m experiments.loss_gradients --pairs ../shared/data/3dmatch --preset 3dmatch --num-pairs 1

For each pair (spread over the source, no augmentation) and each solver temperature, the gradient of every loss
term alone w.r.t. the network parameters at initialisation (``--checkpoint``: at those parameters instead):
its global norm and its cosine with the circle-loss gradient. After global-norm clipping a term whose gradient is
100x the others' sets the update direction alone; a negative cosine means it pulls against the coarse features'
metric learning. This is the measurement behind the training presets' solver temperature
(docs/interpretation.md, "Solver temperature in training").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.common import (
    add_override_args,
    add_verbose_arg,
    checkpoint_or_preset,
    comma_list,
    command,
    lazy,
    nonneg_int,
    positive_int,
)

training = lazy("gmonet_jax.train")
loader, sources = lazy("gmonet_jax.data.loader"), lazy("gmonet_jax.data.sources")
synthetic = lazy("gmonet_jax.data.synthetic")
jax, jnp, optax = lazy("jax"), lazy("jax.numpy"), lazy("optax")


TERMS = ("circle", "pgm", "mbm", "overlap")


def _positive_list(text: str) -> tuple[float, ...]:
    vals = comma_list(float, "numbers")(text)
    if any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return vals


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.loss_gradients", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=Path, help="folder of npz pair files (default: the synthetic training split)")
    p.add_argument("--synthetic-root", type=Path, default=None, help="synthetic dataset cache (default: user cache)")
    p.add_argument("--preset", default="cpu_demo", help="config preset (default cpu_demo)")
    p.add_argument("--checkpoint", type=Path, help="measure at these parameters instead of the initialisation, "
                   "with the checkpoint's stored config (--set overrides applied; --preset ignored)")
    p.add_argument("--num-pairs", type=positive_int, default=2, help="pairs spread over the source (default 2)")
    p.add_argument("--pgmo-eps", type=_positive_list, default=None,
                   help="comma-separated PGMO epsilons to compare (default: the preset's)")
    p.add_argument("--fgmo-eps", type=_positive_list, default=None,
                   help="comma-separated FGMO epsilons to compare (default: the preset's)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="initialisation and FGMO subset seed (default 0)")
    p.add_argument("--json", type=Path, help="write the rows as JSON here")
    add_override_args(p)
    add_verbose_arg(p)
    return p


def term_config(cfg, term: str):
    """``cfg`` with only ``term`` switched on."""
    flags = {f"use_{t}": t == term for t in TERMS}
    return cfg.replace(loss=cfg.loss.replace(**flags))


def gradient_rows(params, batch, cfg, key, pgmo_eps, fgmo_eps) -> list[dict]:
    """One row per (term, epsilon): loss value, gradient norm, cosine with the circle gradient."""
    def grad_of(c):  # eager (one jit per config would compile the whole network each time)
        return jax.value_and_grad(lambda p: training.pair_loss(p, batch, key, c)[0])(params)

    v_circle, g_circle = grad_of(term_config(cfg, "circle"))
    n_circle = optax.tree.norm(g_circle)
    runs = [("circle", None, cfg), ("overlap", None, cfg)]
    runs += [("pgm", e, cfg.replace(pgmo=cfg.pgmo.replace(epsilon=e))) for e in pgmo_eps]
    runs += [("mbm", e, cfg.replace(fgmo=cfg.fgmo.replace(epsilon=e))) for e in fgmo_eps]
    rows = []
    for term, eps, c in runs:
        value, g = (v_circle, g_circle) if term == "circle" else grad_of(term_config(c, term))
        norm = optax.tree.norm(g)
        cos = optax.tree.vdot(g, g_circle) / (norm * n_circle + 1e-30)
        rows.append({"term": term, "epsilon": eps, "loss": float(value), "grad_norm": float(norm),
                     "cos_circle": float(cos)})
    return rows


@command
def main(argv: list[str] | None = None) -> list[dict]:
    args = build_parser().parse_args(argv)
    if args.num_pairs < 1:
        raise SystemExit(f"--num-pairs must be >= 1, got {args.num_pairs}")
    params, cfg = checkpoint_or_preset(args.checkpoint, args.preset, args.overrides)
    if args.pairs is not None:
        if not args.pairs.is_dir():
            raise SystemExit(f"--pairs {args.pairs}: folder not found")
        source = sources.NpzPairSource(args.pairs)
    else:
        source = sources.ThreeDMatchSource(synthetic.ensure_default_dataset(args.synthetic_root), "train")
    source = sources.spread_subset(source, args.num_pairs)
    ladder = loader.calibrate_budget_ladder(source, cfg.data, training=False, num_classes=1)
    batches = [jax.tree.map(jnp.asarray, loader.make_batch(source[i], cfg.data, training=False, ladder=ladder))
               for i in range(len(source))]
    if params is None:
        params = training.init_state(cfg, batches[0], training.make_optimizer(cfg.train, 1), seed=args.seed).params
    pgmo_eps = args.pgmo_eps or (cfg.pgmo.epsilon,)
    fgmo_eps = args.fgmo_eps or (cfg.fgmo.epsilon,)
    rows = []
    print(f"{'pair':>4} {'term':>8} {'eps':>6} {'loss':>8} {'|grad|':>10} {'cos(circle)':>11}")
    for i, b in enumerate(batches):
        for r in gradient_rows(params, b, cfg, jax.random.key(args.seed), pgmo_eps, fgmo_eps):
            d = source.describe(i)
            r["pair"] = f"{d.get('scene')}__{d.get('ref_id')}__{d.get('src_id')}"
            rows.append(r)
            eps = "-" if r["epsilon"] is None else f"{r['epsilon']:g}"
            print(f"{i:>4} {r['term']:>8} {eps:>6} {r['loss']:>8.3f} {r['grad_norm']:>10.2f} "
                  f"{r['cos_circle']:>11.3f}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {"preset": cfg.name, "checkpoint": str(args.checkpoint or ""), "overrides": args.overrides}
        args.json.write_text(json.dumps({**meta, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main()
