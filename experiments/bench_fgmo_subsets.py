"""How many FGMO subsets K? Gradient noise of the mini-batch matching loss and its cost against K.

    python -m experiments.bench_fgmo_subsets                      # 3dmatch preset, the real pair, K = 1 ... 32
    python -m experiments.bench_fgmo_subsets --preset cpu_demo --pairs PATH --subsets 1,2,4,8 --json out.json

The paper (Sec. III-F) samples K subsets of m fine GT correspondences and averages the K plans, but gives no K.
The loss is an average over the K subsets, so its gradient is a Monte-Carlo estimate whose variance falls like
1/K while its cost grows like K. For each K this measures, at the network's initial parameters (or
``--checkpoint``), over ``--draws`` independent subset draws: the gradient of the mini-batch matching loss with
respect to the fine features of both clouds (what the decoder receives), its relative variance
``E|g - E g|^2 / |E g|^2``, and the time of one forward + backward of the FGMO term (solver + loss) on the
fine features. The network forward runs once; the solver runs per K and draw.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from experiments.common import (
    add_override_args,
    add_pair_arg,
    add_verbose_arg,
    checkpoint_or_preset,
    command,
    lazy,
    nonneg_int,
    pair_file,
    positive_int,
    positive_int_list,
)
from gmonet_jax.errors import InputError

losses, training = lazy("gmonet_jax.losses"), lazy("gmonet_jax.train")
loader, sources = lazy("gmonet_jax.data.loader"), lazy("gmonet_jax.data.sources")
gmonet = lazy("gmonet_jax.model.gmonet")
costs, fgmo = lazy("gmonet_jax.solvers.costs"), lazy("gmonet_jax.solvers.fgmo")
jax, jnp, np = lazy("jax"), lazy("jax.numpy"), lazy("numpy")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_fgmo_subsets", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="3dmatch", help="config preset (default 3dmatch)")
    p.add_argument("--checkpoint", type=Path, help="measure at these parameters (its stored config) instead of "
                   "an initialisation")
    p.add_argument("--pairs", type=Path, help="folder of npz pair files (default: shared/data/3dmatch)")
    add_pair_arg(p)
    p.add_argument("--subsets", type=positive_int_list, default=(1, 2, 4, 8, 16, 32),
                   help="values of K (default 1,2,4,8,16,32)")
    p.add_argument("--draws", type=positive_int, default=16, help="independent subset draws per K (default 16)")
    p.add_argument("--repeats", type=positive_int, default=5, help="timed calls per K (median; default 5)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="initialisation and subset seed (default 0)")
    p.add_argument("--json", type=Path, help="write the rows as JSON here")
    add_override_args(p)
    add_verbose_arg(p)
    return p


def mbm_loss_fn(cfg):
    """(fine feats (2, Nf, D), fine points (2, Nf, 3), corr, corr_mask, key) -> mini-batch matching loss."""
    def loss(feats, points, corr, corr_mask, key):
        fo = fgmo.fgmo_minibatch(key, costs.Side(feats[0], points[0]), costs.Side(feats[1], points[1]), corr,
                                 corr_mask, cfg.fgmo)
        return losses.minibatch_matching_loss(fo.plans, fo.subset_valid, fo.node_mask)[0]

    return loss


def measure(out, batch, cfg, subsets, draws: int, repeats: int, seed: int) -> list[dict]:
    """One row per K: relative gradient variance over ``draws`` subset draws, mean loss, seconds per call."""
    rows = []
    for k in subsets:
        c = cfg.replace(fgmo=cfg.fgmo.replace(num_subsets=int(k)))
        vg = jax.jit(jax.value_and_grad(mbm_loss_fn(c)))
        keys = jax.random.split(jax.random.key(seed), draws)
        grads, values = [], []
        for key in keys:
            v, g = vg(out.fine_feats, out.fine_points, batch.corr, batch.corr_mask, key)
            values.append(float(v))
            grads.append(np.asarray(g, np.float64).ravel())
        g = np.stack(grads)  # (draws, 2 * Nf * D)
        mean = g.mean(0)
        rel_var = float(np.mean(np.sum((g - mean) ** 2, axis=1)) / max(np.sum(mean**2), 1e-300))
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(vg(out.fine_feats, out.fine_points, batch.corr, batch.corr_mask, keys[0]))
            times.append(time.perf_counter() - t)
        rows.append({"K": int(k), "m": c.fgmo.subset_size, "loss_mean": statistics.mean(values),
                     "loss_std": statistics.pstdev(values), "grad_rel_variance": rel_var,
                     "grad_norm": float(np.mean(np.linalg.norm(g, axis=1))),
                     "seconds": statistics.median(times), "draws": draws})
    return rows


@command
def main(argv: list[str] | None = None) -> list[dict]:
    args = build_parser().parse_args(argv)
    params, cfg = checkpoint_or_preset(args.checkpoint, args.preset, args.overrides)
    if args.pairs is not None and not args.pairs.is_dir():
        raise InputError(f"--pairs {args.pairs}: folder not found")
    sample = sources.NpzPairSource([pair_file(args.pair, args.pairs)])[0]
    ladder = loader.calibrate_budget_ladder(sources.ListSource([sample]), cfg.data, training=False, num_classes=1)
    batch = jax.tree.map(jnp.asarray, loader.make_batch(sample, cfg.data, training=False, ladder=ladder))
    if params is None:
        params = training.init_state(cfg, batch, training.make_optimizer(cfg.train, 1), seed=args.seed).params
    out = jax.jit(gmonet.apply, static_argnums=2)(params, batch, cfg.model)
    gt, nf = int(batch.corr_mask.sum()), int(batch.lengths[0, cfg.data.fine_level])
    print(f"{cfg.name}: pair {args.pair}, fine level {cfg.model.fine_level} ({nf} ref points, "
          f"{cfg.model.fine_dim} channels), {gt} GT correspondences, m = {cfg.fgmo.subset_size}, "
          f"{args.draws} draws per K")
    print(f"{'K':>4} {'loss':>8} {'loss sd':>8} {'rel var':>9} {'|grad|':>10} {'seconds':>8}")
    rows = measure(out, batch, cfg, args.subsets, args.draws, args.repeats, args.seed)
    for r in rows:
        print(f"{r['K']:>4} {r['loss_mean']:>8.4f} {r['loss_std']:>8.4f} {r['grad_rel_variance']:>9.3f} "
              f"{r['grad_norm']:>10.4g} {r['seconds']:>8.3f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"preset": cfg.name, "pair": args.pair, "gt_correspondences": gt,
                                         "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
