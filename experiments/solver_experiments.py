"""Solver studies on synthetic graphs: assignment accuracy vs feature noise and vs outlier ratio.

    python -m experiments.solver_experiments [--n 64] [--trials 8] [--out DIR] [--geometry-intra]

For every setting, ``--trials`` random problems (gmonet_jax.solvers.synthetic.make_pfgw_problem) are stacked
and solved in one batched call each by PGMO (partial FGW, mass s = inlier fraction), FGMO (full graph matching,
doubly stochastic) and Sinkhorn on C^PQ alone (the no-graph baseline). Accuracy = fraction of inlier columns
whose argmax row is the true match. Writes ``solver_experiments.json`` and ``solver_experiments.png`` to --out.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from experiments.common import add_verbose_arg, command, nonneg_float, positive_int


@command
def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=positive_int, default=64, help="points per graph")
    ap.add_argument("--trials", type=positive_int, default=8, help="problems per setting (one batched solve)")
    ap.add_argument("--noise", default="0.3,0.6,1.0,1.5,2.0,2.5", help="feature noise levels")
    ap.add_argument("--outliers", default="0.0,0.2,0.4,0.6", help="outlier ratios")
    ap.add_argument("--base-noise", type=nonneg_float, default=1.0, help="feature noise of the outlier sweep")
    ap.add_argument("--alpha", type=nonneg_float, default=0.5, help="geometric weight in the intra costs")
    ap.add_argument("--geometry-intra", action="store_true", help="intra costs from positions only")
    ap.add_argument("--out", type=Path, default=Path("results/solver_experiments"))
    ap.add_argument("--device", default=None, help="JAX platform (cpu, gpu, ...)")
    add_verbose_arg(ap)
    args = ap.parse_args(argv)
    if args.device:
        import os

        os.environ["JAX_PLATFORMS"] = args.device

    import jax
    import jax.numpy as jnp
    import numpy as np

    from gmonet_jax.config import FGMOConfig, PGMOConfig
    from gmonet_jax.solvers import fgmo, pgmo, use_cpu_cores
    from gmonet_jax.solvers.sinkhorn import sinkhorn
    from gmonet_jax.solvers.synthetic import make_pfgw_problem, recovered_fraction

    use_cpu_cores()  # one host device per core: solve_batch splits each batch across them (no-op on accelerators)
    pcfg = PGMOConfig(gw_weight=1.0)
    fcfg = FGMOConfig()
    sink = jax.jit(jax.vmap(lambda c: sinkhorn(c, epsilon=0.01, num_iters=300).plan))

    def run_setting(noise, outliers, seed0):
        ds = [make_pfgw_problem(args.n, outliers, feat_noise=noise, alpha=args.alpha, seed=seed0 + t,
                                geometry_only_intra=args.geometry_intra) for t in range(args.trials)]
        st = lambda k: jnp.asarray(np.stack([d[k] for d in ds]))
        s = jnp.asarray(np.stack([d["s"] for d in ds]))
        pp = pgmo.PGMOProblem(st("CPQ"), st("C1"), st("C2"), st("p"), st("q"), s)
        ones = jnp.ones((args.trials, args.n), bool)
        fp = fgmo.FGMOProblem(st("CPQ"), st("C1"), st("C2"), ones, ones)
        plans = {
            "pgmo": pgmo.solve_batch(pp, pcfg).plan,
            "fgmo": fgmo.solve_batch(fp, fcfg).plan,
            "sinkhorn": sink(st("CPQ")),
        }
        return {k: float(np.mean([recovered_fraction(v[t], ds[t]["match_of_col"]) for t in range(args.trials)]))
                for k, v in plans.items()}

    t0 = time.perf_counter()
    noise_levels = [float(x) for x in args.noise.split(",")]
    outlier_levels = [float(x) for x in args.outliers.split(",")]
    res = {"n": args.n, "trials": args.trials, "alpha": args.alpha, "geometry_intra": args.geometry_intra,
           "backend": jax.default_backend(), "noise_sweep": [], "outlier_sweep": []}
    for i, nz in enumerate(noise_levels):
        res["noise_sweep"].append({"feat_noise": nz, "outliers": 0.3, **run_setting(nz, 0.3, 1000 * i)})
        print("noise", res["noise_sweep"][-1])
    for i, ol in enumerate(outlier_levels):
        res["outlier_sweep"].append({"feat_noise": args.base_noise, "outliers": ol,
                                     **run_setting(args.base_noise, ol, 50000 + 1000 * i)})
        print("outliers", res["outlier_sweep"][-1])
    res["seconds"] = time.perf_counter() - t0

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "solver_experiments.json").write_text(json.dumps(res, indent=1))
    _plot(res, args.out / "solver_experiments.png")
    print(f"wrote {args.out}/solver_experiments.json and .png in {res['seconds']:.0f} s")
    return res


def _plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    for key, label in (("pgmo", "PGMO (partial FGW)"), ("fgmo", "FGMO (full GM)"), ("sinkhorn", "Sinkhorn on C^PQ")):
        ax[0].plot([r["feat_noise"] for r in res["noise_sweep"]], [r[key] for r in res["noise_sweep"]],
                   marker="o", label=label)
        ax[1].plot([r["outliers"] for r in res["outlier_sweep"]], [r[key] for r in res["outlier_sweep"]],
                   marker="o", label=label)
    ax[0].set(xlabel="feature noise (x 1/sqrt(d))", ylabel="inlier assignments recovered",
              title=f"30% outliers, N={res['n']}")
    ax[1].set(xlabel="outlier ratio", title=f"feature noise {res['outlier_sweep'][0]['feat_noise']}")
    ax[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
