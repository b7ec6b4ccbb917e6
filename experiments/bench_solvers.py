"""Benchmark the graph-matching solvers (PGMO, FGMO) against POT, batched vs looped, and over problem size.

    python -m experiments.bench_solvers [--json PATH] [--plots DIR] [--device cpu|gpu] [--quick] [--cpu-devices N]

Runs on whatever JAX backend is present (``--device`` picks one). Uses ``shared/data/solvers/
pfgw_N256_out30_seed0.npz`` when present, otherwise the same recipe from :mod:`gmonet_jax.solvers.synthetic`.
Prints a table; ``--json`` writes (at least) pgmo_ms, pgmo_recovered, pot_exact_ms, pot_exact_recovered,
pot_entropic_ms, pot_entropic_recovered, pgmo_batch32_ms, pgmo_loop32_ms, pot_exact_loop32_ms, fgmo_batched_ms,
fgmo_loop_ms, plus the vmap / lax.map variants, the scaling table and the machine. ``--plots`` saves
objective-vs-iteration and time-vs-size PNGs. Times are medians of repeated calls after compilation. On a CPU
backend the run exposes one XLA host device per core (``--cpu-devices``); the loop baseline runs on the first.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

from experiments.common import add_verbose_arg, comma_list, command, lazy, median_times, nonneg_int, positive_int
from gmonet_jax.config import FGMOConfig, PGMOConfig
from gmonet_jax.paths import shared_data_dir

solvers, costs, fgmo = lazy("gmonet_jax.solvers"), lazy("gmonet_jax.solvers.costs"), lazy("gmonet_jax.solvers.fgmo")
pgmo, synthetic = lazy("gmonet_jax.solvers.pgmo"), lazy("gmonet_jax.solvers.synthetic")
jax, jnp, np = lazy("jax"), lazy("jax.numpy"), lazy("numpy")
matplotlib, plt = lazy("matplotlib"), lazy("matplotlib.pyplot")
# ott-jax is optional (the bench extra): _scaling catches its absence when _ott_gw first reads one of these
geometry = lazy("ott.geometry.geometry")
quadratic_problem = lazy("ott.problems.quadratic.quadratic_problem")
ott_sinkhorn = lazy("ott.solvers.linear.sinkhorn")
gromov_wasserstein = lazy("ott.solvers.quadratic.gromov_wasserstein")


_CPU_MS: dict = {}  # label -> median process CPU ms of the last timing (robust to other load on the machine)


def _timeit(fn, repeats: int, label: str | None = None, block: bool = True) -> float:
    """Median wall time in ms of fn() (result blocked on), after one warm-up call; CPU time goes to _CPU_MS."""
    wall, cpu = median_times(fn, repeats, block=block)
    if label is not None:
        _CPU_MS[label] = 1e3 * cpu
    return 1e3 * wall


def _host_time(fn, repeats: int, label: str | None = None) -> float:
    """:func:`_timeit` of host code (nothing to block on)."""
    return _timeit(fn, repeats, label, block=False)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_solvers", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--plots", type=Path, default=None, help="folder for the PNG plots")
    ap.add_argument("--device", default=None, help="JAX platform (cpu, gpu, ...); default: JAX's default")
    ap.add_argument("--repeats", type=positive_int, default=7, help="timed calls per point (median; default 7)")
    ap.add_argument("--sizes", type=comma_list(int, "sizes", minimum=2), default=(64, 128, 256, 512, 1024),
                    help="comma-separated problem sizes N of the scaling table (default 64,128,256,512,1024)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: 2 repeats, sizes 64 and 256, POT's exact solver once, no ott-jax")
    ap.add_argument("--cpu-devices", type=nonneg_int, default=0,
                    help="XLA host devices on a CPU backend (default 0: one per core, so that solve_batch's "
                         "'split' runs one chunk per core; 1: plain JAX's single device)")
    add_verbose_arg(ap)
    return ap


@command
def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    if args.device:
        jax.config.update("jax_platforms", args.device)
    solvers.use_cpu_cores(args.cpu_devices or None)  # before any JAX operation
    reps = 2 if args.quick else args.repeats
    sizes = [64, 256] if args.quick else list(args.sizes)
    res: dict = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores, backend={jax.default_backend()}, "
                   f"devices={[d.device_kind for d in jax.devices()]}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "local_devices": jax.local_device_count(),
    }
    d = _reference_problem(res)
    # The README objective (<CPQ,G> + sum (C1-C2)^2 G G = 2 x POT's with alpha 0.5): gw_weight = 1.
    cfg = PGMOConfig(gw_weight=1.0)
    res["pgmo_config"] = repr(cfg)
    ot = _pot()
    out, prob = _single_pgmo(d, cfg, reps, res)
    if ot is not None:
        _pot_baselines(ot, d, prob, reps, res, entropic=not args.quick)
    _batched_pgmo(None if args.quick else ot, d, cfg, reps, res)
    fo = _fgmo(reps, res)
    res["scaling"] = _scaling(None if args.quick else ot, sizes, cfg, reps, res, with_ott=not args.quick)
    res["cpu_ms"] = dict(_CPU_MS)
    for a, b in (("pgmo_batch32", "pgmo_loop32"), ("fgmo_batched", "fgmo_loop")):
        m = res["pgmo_batch_method"] if a.startswith("pgmo") else res["fgmo_batch_method"]
        key = f"pgmo_{m}32" if a.startswith("pgmo") else f"fgmo_{m}"
        res[f"{a}_speedup_wall"] = res[b + "_ms"] / res[a + "_ms"]
        res[f"{a}_speedup_cpu"] = _CPU_MS[b] / _CPU_MS[key]

    _print_table(res)
    if args.plots is not None:
        _plots(args.plots, out, fo, res["scaling"])
        res["plots"] = str(args.plots)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=1, default=float))
    return res


def _pot():
    """POT (a test-only dependency) or None."""
    try:
        import ot  # optional
    except ImportError:
        return None
    return ot


def _reference_problem(res: dict) -> dict:
    """The shared N = 256, 30 % outlier problem (or the same recipe when the shared data is absent)."""
    root = shared_data_dir()
    f = None if root is None else root / "solvers" / "pfgw_N256_out30_seed0.npz"
    if f is not None and f.is_file():
        res["problem"] = "shared/data/solvers/pfgw_N256_out30_seed0.npz"
        return dict(np.load(f))
    res["problem"] = "synthetic make_pfgw_problem(256, 0.3, seed=0) (shared data absent)"
    return synthetic.make_pfgw_problem(256, 0.3, seed=0)


def _problem_of(dd: dict):
    return pgmo.pgmo_problem(*(jnp.asarray(dd[k]) for k in ("CPQ", "C1", "C2")), float(dd["s"]),
                             jnp.asarray(dd["p"]), jnp.asarray(dd["q"]))


def _f64(dd: dict, key: str):  # -> float64 numpy array
    return np.asarray(dd[key], np.float64)


def _pot_exact(ot, dd: dict):
    return ot.gromov.partial_fused_gromov_wasserstein(
        _f64(dd, "CPQ"), _f64(dd, "C1"), _f64(dd, "C2"), _f64(dd, "p"), _f64(dd, "q"), m=float(dd["s"]), alpha=0.5)


def _single_pgmo(d: dict, cfg, reps: int, res: dict):
    """One PGMO solve of the reference problem: time, recovery, objective, feasibility."""
    prob = _problem_of(d)
    out = pgmo.solve(prob, cfg)
    res["pgmo_ms"] = _timeit(lambda: pgmo.solve(prob, cfg).plan, reps, "pgmo")
    res["pgmo_recovered"] = synthetic.recovered_fraction(out.plan, d["match_of_col"])
    res["pgmo_objective"] = float(out.objective)
    res["pgmo_row_error"] = float(out.row_error)
    res["pgmo_mass_error"] = float(out.mass_error)
    return out, prob


def _pot_baselines(ot, d: dict, prob, reps: int, res: dict, entropic: bool = True) -> None:
    """POT's exact partial FGW and (``entropic``) its best entropic variant on the reference problem."""
    match = d["match_of_col"]
    g_ex = _pot_exact(ot, d)
    res["pot_exact_ms"] = _host_time(lambda: _pot_exact(ot, d), reps, "pot_exact")
    res["pot_exact_recovered"] = synthetic.recovered_fraction(g_ex, match)
    res["pot_exact_objective"] = float(pgmo.pgmo_objective(jnp.asarray(g_ex, jnp.float32), prob, 1.0))
    if not entropic:
        return
    best = None
    for reg in (0.01, 0.05):
        def ent(reg=reg):
            return ot.gromov.entropic_partial_fused_gromov_wasserstein(
                _f64(d, "CPQ"), _f64(d, "C1"), _f64(d, "C2"), _f64(d, "p"), _f64(d, "q"), reg=reg,
                m=float(d["s"]), alpha=0.5)
        rec = synthetic.recovered_fraction(ent(), match)
        ms = _host_time(ent, max(1, reps // 3))
        res[f"pot_entropic_reg{reg}_ms"], res[f"pot_entropic_reg{reg}_recovered"] = ms, rec
        if best is None or rec > best[1]:
            best = (ms, rec, reg)
    res["pot_entropic_ms"], res["pot_entropic_recovered"], res["pot_entropic_reg"] = best


def _time_batch_methods(res: dict, name: str, tag: str, batched_key: str, single, probs, solve_batch, stacked, cfg,
                        reps: int) -> None:
    """Times a Python loop of ``single`` over ``probs`` (``res[name_loop<tag>_ms]``) and ``solve_batch`` by each
    method (``res[name_<method><tag>_ms]``); records the method ``cfg.batch_method`` resolves to
    (``res[name_batch_method]``) and its time (``res[batched_key]``)."""
    res[f"{name}_loop{tag}_ms"] = _timeit(lambda: [single(p) for p in probs], max(1, reps // 2), f"{name}_loop{tag}")
    for method in ("vmap", "map", "split"):
        res[f"{name}_{method}{tag}_ms"] = _timeit(lambda m=method: solve_batch(stacked, cfg, m).plan,
                                                  max(1, reps // 2), f"{name}_{method}{tag}")
    res[f"{name}_batch_method"] = solvers.resolve_batch_method(cfg.batch_method)
    res[batched_key] = res[f"{name}_{res[f'{name}_batch_method']}{tag}_ms"]


def _batched_pgmo(ot, d: dict, cfg, reps: int, res: dict) -> None:
    """32 problems of N = 256 (seeds of the same recipe): a loop of jitted solves vs each batch method."""
    batch = [d] + [synthetic.make_pfgw_problem(256, 0.3, seed=100 + i) for i in range(31)]
    probs = [_problem_of(dd) for dd in batch]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *probs)
    # the loop baseline: jitted single solves (pgmo.solve without its host-side validation), full outputs
    single = jax.jit(lambda p: pgmo.pgmo_solve(p, cfg))  # the whole output, as solve_batch returns
    _time_batch_methods(res, "pgmo", "32", "pgmo_batch32_ms", single, probs, pgmo.solve_batch, stacked, cfg, reps)
    out_b = pgmo.solve_batch(stacked, cfg)
    res["pgmo_batch32_recovered_mean"] = float(np.mean(
        [synthetic.recovered_fraction(out_b.plan[i], dd["match_of_col"]) for i, dd in enumerate(batch)]))
    if ot is not None:
        res["pot_exact_loop32_ms"] = _host_time(lambda: [_pot_exact(ot, dd) for dd in batch], 1, "pot_exact_loop32")


def _fgmo(reps: int, res: dict):
    """FGMO on K = 32 subsets of m = 128 (noisy permuted copies): loop vs batch methods; then the training entry
    point (32 subsets of 128 sampled from 2000 GT pairs, one jitted call). Returns the batched output."""
    fcfg = FGMOConfig(num_subsets=32, subset_size=128)
    res["fgmo_config"] = repr(fcfg)
    fprobs, fmatch = [], []
    for i in range(32):
        dd = synthetic.make_pfgw_problem(128, 0.0, feat_noise=1.0, alpha=0.01, seed=200 + i)
        fx, x, fy, y = (jnp.asarray(dd[k]) for k in ("FX", "X", "FY", "Y"))
        fprobs.append(fgmo.fgmo_problem(costs.inter_affinity(fx, fy), costs.intra_affinity(fx, x, 0.01),
                                        costs.intra_affinity(fy, y, 0.01)))
        fmatch.append(dd["match_of_col"])
    fstack = jax.tree.map(lambda *a: jnp.stack(a), *fprobs)
    fsingle = jax.jit(lambda p: fgmo.fgmo_solve(p, fcfg))  # full outputs, as solve_batch
    _time_batch_methods(res, "fgmo", "", "fgmo_batched_ms", fsingle, fprobs, fgmo.solve_batch, fstack, fcfg, reps)
    fo = fgmo.solve_batch(fstack, fcfg)
    res["fgmo_recovered_mean"] = float(np.mean([synthetic.recovered_fraction(fo.plan[i], fmatch[i])
                                                for i in range(32)]))
    n_f = 2000
    dd = synthetic.make_pfgw_problem(n_f, 0.0, feat_noise=1.0, alpha=0.01, seed=7, dim=32)
    corr = jnp.asarray(np.stack([dd["match_of_col"], np.arange(n_f)], 1).astype(np.int32))
    ref, src = (costs.Side(jnp.asarray(dd[f]), jnp.asarray(dd[x])) for f, x in (("FX", "X"), ("FY", "Y")))
    mb = jax.jit(lambda k: fgmo.fgmo_minibatch(k, ref, src, corr, jnp.ones(n_f, bool), fcfg))
    res["fgmo_minibatch_K32_m128_ms"] = _timeit(lambda: mb(jax.random.key(0)).plans, max(1, reps // 2))
    return fo


def _scaling(ot, sizes, cfg, reps: int, res: dict, with_ott: bool = True) -> list[dict]:
    """PGMO time and compiled peak temp memory vs N, beside POT exact (N <= 512) and ott-jax's balanced GW."""
    scaling = []
    for n in sizes:
        dd = synthetic.make_pfgw_problem(n, 0.3, seed=n)
        pr = _problem_of(dd)
        fn = jax.jit(lambda p: pgmo.pgmo_solve(p, cfg))
        mem = fn.lower(pr).compile().memory_analysis()
        temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
        row = {"n": n, "pgmo_ms": _timeit(lambda p=pr, f=fn: f(p).plan, max(1, reps // 3 if n >= 512 else reps)),
               "pgmo_recovered": synthetic.recovered_fraction(fn(pr).plan, dd["match_of_col"]),
               "pgmo_temp_mib": None if temp is None else temp / 2**20}
        if ot is not None and n <= 512:
            row["pot_exact_ms"] = _host_time(lambda dd=dd: _pot_exact(ot, dd), 1 if n >= 512 else 3)
        if not with_ott:
            scaling.append(row)
            continue
        try:
            ott_jit = jax.jit(functools.partial(_ott_gw, pr))
            row["ott_gw_balanced_ms"] = _timeit(ott_jit, max(1, reps // 3))
            row["ott_gw_recovered"] = synthetic.recovered_fraction(ott_jit(), dd["match_of_col"])
        except Exception as e:  # optional benchmark-only dependency (the `bench` extra)
            row["ott_gw_balanced_ms"] = None
            res.setdefault("ott_note", f"ott-jax not used: {type(e).__name__}: {str(e)[:80]}")
        scaling.append(row)
    return scaling


def _ott_gw(pr):
    """ott-jax's balanced fused GW on the same costs (20 outer iterations at epsilon 0.03)."""
    geom_xx = geometry.Geometry(cost_matrix=pr.cost_p)
    geom_yy = geometry.Geometry(cost_matrix=pr.cost_q)
    geom_xy = geometry.Geometry(cost_matrix=pr.cost_pq)
    qp = quadratic_problem.QuadraticProblem(geom_xx, geom_yy, geom_xy, fused_penalty=1.0)
    solver = gromov_wasserstein.GromovWasserstein(ott_sinkhorn.Sinkhorn(), epsilon=0.03, max_iterations=20)
    return solver(qp).matrix


def _print_table(res: dict) -> None:
    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    print(f"# bench_solvers  {res['date']}  {res['machine']}")
    keys = ["pgmo_ms", "pgmo_recovered", "pgmo_objective", "pot_exact_ms", "pot_exact_recovered",
            "pot_exact_objective", "pot_entropic_ms", "pot_entropic_recovered", "pot_entropic_reg",
            "pgmo_loop32_ms", "pgmo_vmap32_ms", "pgmo_map32_ms", "pgmo_split32_ms", "pgmo_batch32_ms",
            "pgmo_batch_method",
            "pot_exact_loop32_ms", "fgmo_loop_ms", "fgmo_vmap_ms", "fgmo_map_ms", "fgmo_split_ms", "fgmo_batched_ms",
            "fgmo_batch_method", "fgmo_recovered_mean", "fgmo_minibatch_K32_m128_ms", "pgmo_batch32_speedup_wall",
            "pgmo_batch32_speedup_cpu", "fgmo_batched_speedup_wall", "fgmo_batched_speedup_cpu"]
    for k in keys:
        if k in res:
            print(f"{k:32s} {fmt(res[k])}")
    print("process CPU ms:", {k: round(v, 1) for k, v in res["cpu_ms"].items()})
    print(f"{'N':>6s} {'pgmo_ms':>10s} {'temp_MiB':>9s} {'recovered':>9s} {'pot_ms':>9s} {'ott_gw_ms':>10s}")
    for r in res["scaling"]:
        print(f"{r['n']:6d} {r['pgmo_ms']:10.2f} {fmt(r['pgmo_temp_mib']):>9s} {r['pgmo_recovered']:9.3f} "
              f"{fmt(r.get('pot_exact_ms', '-')):>9s} {fmt(r.get('ott_gw_balanced_ms')):>10s}")


def _plots(folder: Path, pgmo_out, fgmo_out, scaling) -> None:
    matplotlib.use("Agg")
    folder.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    ax[0].plot(np.asarray(pgmo_out.objectives), marker="o")
    ax[0].set(title="PGMO, pfgw N=256 30% outliers", xlabel="outer iteration", ylabel="objective")
    fo = np.asarray(fgmo_out.objectives)
    ax[1].plot(fo.T, color="C1", alpha=0.3)
    ax[1].set(title="FGMO, 32 subsets m=128", xlabel="outer iteration", ylabel="objective")
    fig.tight_layout()
    fig.savefig(folder / "solvers_objective_vs_iteration.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    n = [r["n"] for r in scaling]
    ax.loglog(n, [r["pgmo_ms"] for r in scaling], marker="o", label="PGMO (jax)")
    pot = [(r["n"], r["pot_exact_ms"]) for r in scaling if r.get("pot_exact_ms")]
    if pot:
        ax.loglog(*zip(*pot, strict=True), marker="s", label="POT exact partial FGW")
    ott = [(r["n"], r["ott_gw_balanced_ms"]) for r in scaling if r.get("ott_gw_balanced_ms")]
    if ott:
        ax.loglog(*zip(*ott, strict=True), marker="^", label="ott-jax GW (balanced)")
    ax.set(xlabel="N", ylabel="ms per solve", title="time vs problem size")
    ax.legend()
    fig.tight_layout()
    fig.savefig(folder / "solvers_time_vs_size.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
