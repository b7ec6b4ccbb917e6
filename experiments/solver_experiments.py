"""Solver studies on synthetic graphs: where partial graph matching wins, how it converges, how it scales.

    python -m experiments.solver_experiments --study all --out results/solvers          # ~10 min on 2 CPU cores
    python -m experiments.solver_experiments --study outliers --quick --out /tmp/s      # a smoke run (seconds)

Studies (``--study NAME``, or ``all``); each writes ``OUT/<study>.json`` and ``OUT/<study>.png``:

* ``outliers`` - outlier ratio 0 ... 0.8: match precision (of the matches a method outputs, the fraction that
  are true), recall (of the true matches, the fraction output) and the share of the plan's mass on outlier
  rows / columns, for PGMO at the true mass s and at s -+ 20 %, FGMO (full graph matching), balanced Sinkhorn
  on C^PQ and POT's exact partial FGW (the oracle). A method outputs column j's arg-max row when the column
  carries at least half of its capacity (``match_threshold``).
* ``symmetry`` - ambiguous features (the same feature on groups of nodes, as on walls, floors and repeated
  furniture), so that only geometry disambiguates: accuracy against the geometric weight alpha of the intra
  costs and PGMO's GW weight, beside feature-only Sinkhorn.
* ``convergence`` - PGMO's objective per outer iteration for eps and L (Dykstra steps) sweeps and the literal
  Algorithm 1 (cold duals, no repair) beside the warm-started form, relative to POT's exact objective; and the
  feasibility of the plan (largest relative marginal excess before the final repair) against K.
* ``scaling`` - seconds per problem against N (one jitted solve; POT exact partial FGW and, when installed,
  ott-jax's balanced GW on the same problems) and against the batch size B at fixed N (vmap / lax.map / split
  over the CPU cores / a Python loop of ``pgmo.solve``). The device kind is recorded.
* ``gradients`` - unrolled gradients of the matching scores (what the PGM loss sees) against central finite
  differences in float64, and their norm against eps and K: why training uses a high solver temperature.

Problems come from :mod:`gmonet_jax.solvers.synthetic` with fixed seeds, and are solved through the public
solver API only (``pgmo.solve`` / ``pgmo.solve_batch`` / ``pgmo.pgmo_solve``, ``fgmo.solve_batch``,
``sinkhorn.sinkhorn``), so the studies double as its example code. ``--quick`` runs every study at a tiny size
(the CI smoke test).
"""

from __future__ import annotations

import argparse
import functools
import json
import time
import warnings
from pathlib import Path

from experiments.common import add_verbose_arg, check_output_dir, command, lazy, median_times, positive_int
from gmonet_jax.config import FGMOConfig, PGMOConfig

solvers, fgmo, pgmo = lazy("gmonet_jax.solvers"), lazy("gmonet_jax.solvers.fgmo"), lazy("gmonet_jax.solvers.pgmo")
sinkhorn, synthetic = lazy("gmonet_jax.solvers.sinkhorn"), lazy("gmonet_jax.solvers.synthetic")
jax, jnp, np = lazy("jax"), lazy("jax.numpy"), lazy("numpy")
matplotlib, plt = lazy("matplotlib"), lazy("matplotlib.pyplot")
ot = lazy("ot")


STUDIES = ("outliers", "symmetry", "convergence", "scaling", "gradients")
MATCH_THRESHOLD = 0.5  # a column is matched when it carries at least this fraction of its capacity


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.solver_experiments", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--study", default="all", choices=STUDIES + ("all",), help="which study (default all)")
    p.add_argument("--out", type=Path, default=Path("results/solver_experiments"),
                   help="output folder for <study>.json / <study>.png (default %(default)s)")
    p.add_argument("--quick", action="store_true", help="tiny sizes: every study in seconds (smoke test)")
    p.add_argument("--n", type=positive_int, default=None, help="nodes per graph (default 64; --quick 16)")
    p.add_argument("--trials", type=positive_int, default=None,
                   help="problems per setting, solved as one batch (default 16; --quick 2)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the problems (default 0)")
    add_verbose_arg(p)
    return p


# ----------------------------------------------------------------------------------------------- helpers


def _device() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": d.device_kind, "devices": jax.device_count()}


def _stack_pgmo(problems, masses=None):
    """Stack make_pfgw_problem dicts into one batched PGMOProblem (masses: override of s per problem)."""
    st = lambda k: jnp.asarray(np.stack([d[k] for d in problems]))  # noqa: E731
    s = np.asarray([d["s"] for d in problems] if masses is None else masses, np.float32)
    return pgmo.PGMOProblem(st("CPQ"), st("C1"), st("C2"), st("p"), st("q"), jnp.asarray(s))


def _stack_fgmo(problems):
    st = lambda k: jnp.asarray(np.stack([d[k] for d in problems]))  # noqa: E731
    b, n = len(problems), problems[0]["CPQ"].shape[0]
    ones = jnp.ones((b, n), bool)
    return fgmo.FGMOProblem(st("CPQ"), st("C1"), st("C2"), ones, jnp.ones((b, problems[0]["CPQ"].shape[1]), bool))


@functools.cache
def _batched_sinkhorn(epsilon: float, iters: int):
    """One jitted, vmapped balanced Sinkhorn per setting (compiled once per batch shape, not per call)."""
    return jax.jit(jax.vmap(lambda c: sinkhorn.sinkhorn(c, epsilon=epsilon, num_iters=iters).plan))


def _sinkhorn_batch(problems, epsilon=0.01, iters=300):
    return np.asarray(_batched_sinkhorn(epsilon, iters)(jnp.asarray(np.stack([d["CPQ"] for d in problems]))))


def _pot_partial(d, mass=None):
    """POT's exact partial FGW on one problem (float64; alpha 0.5 = our gw_weight 1 objective up to a factor 2)."""
    f64 = lambda k: np.asarray(d[k], np.float64)  # noqa: E731
    m = float(d["s"] if mass is None else mass)
    return ot.gromov.partial_fused_gromov_wasserstein(f64("CPQ"), f64("C1"), f64("C2"), f64("p"), f64("q"), m=m,
                                                      alpha=0.5)


def match_metrics(plan, match_of_col, capacity) -> dict:
    """Precision / recall of the matches a plan outputs, and its mass on outliers.

    Column j outputs (argmax_i plan[i, j], j) when its mass is at least MATCH_THRESHOLD x ``capacity[j]`` (what
    a full column carries: q_j for a partial plan, 1 for FGMO's doubly stochastic one). Outlier rows are the rows
    no inlier column matches. ``outlier_mass``: mean over the two sides of the share of the plan's mass on
    outlier rows (resp. columns)."""
    plan = np.asarray(plan, np.float64)
    match = np.asarray(match_of_col)
    inl_col = match >= 0
    inl_row = np.zeros(plan.shape[0], bool)
    inl_row[match[inl_col]] = True
    col_mass = plan.sum(0)
    out = col_mass >= MATCH_THRESHOLD * np.asarray(capacity, np.float64)
    best = plan.argmax(0)
    correct = out & inl_col & (best == match)
    total = max(plan.sum(), 1e-300)
    return {"precision": float(correct.sum() / out.sum()) if out.any() else float("nan"),
            "recall": float(correct.sum() / max(inl_col.sum(), 1)),
            "outlier_mass": float(0.5 * (plan[~inl_row].sum() + plan[:, ~inl_col].sum()) / total),
            "matches_output": int(out.sum())}


def _mean_metrics(rows: list[dict]) -> dict:
    return {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}


def _save(out: Path, name: str, res: dict, fig) -> None:
    (out / f"{name}.json").write_text(json.dumps(res, indent=1))
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=120)
    plt.close(fig)


def _subtitle(res: dict) -> str:
    dev = res["device"]
    return f"N = {res['n']}, {res['trials']} problems per point, {dev['device_kind']} ({dev['platform']})"


# ------------------------------------------------------------------------------------------------ studies


def study_outliers(n: int, trials: int, seed: int, quick: bool) -> tuple[dict, object]:
    ratios = [0.0, 0.5] if quick else [0.0, 0.2, 0.4, 0.6, 0.8]
    pcfg, fcfg = PGMOConfig(gw_weight=1.0), FGMOConfig()
    methods = {k: {"precision": [], "recall": [], "outlier_mass": []}
               for k in ("pgmo", "pgmo_s_minus20", "pgmo_s_plus20", "fgmo", "sinkhorn", "pot_partial")}
    for r_i, ratio in enumerate(ratios):
        ds = [synthetic.make_pfgw_problem(n, ratio, feat_noise=1.0, alpha=0.5, seed=seed + 1000 * r_i + t)
              for t in range(trials)]
        s = np.array([d["s"] for d in ds])
        q = np.stack([d["q"] for d in ds])
        plans = {"pgmo": pgmo.solve_batch(_stack_pgmo(ds), pcfg).plan,
                 "pgmo_s_minus20": pgmo.solve_batch(_stack_pgmo(ds, 0.8 * s), pcfg).plan,
                 "pgmo_s_plus20": pgmo.solve_batch(_stack_pgmo(ds, np.minimum(1.2 * s, 1.0)), pcfg).plan,
                 "fgmo": fgmo.solve_batch(_stack_fgmo(ds), fcfg).plan,
                 "sinkhorn": _sinkhorn_batch(ds),
                 "pot_partial": np.stack([_pot_partial(d) for d in ds])}
        caps = {"fgmo": np.ones_like(q)}  # doubly stochastic: a full column carries 1, the others q_j
        for name, plan in plans.items():
            cap = caps.get(name, q)
            m = _mean_metrics([match_metrics(plan[t], ds[t]["match_of_col"], cap[t]) for t in range(trials)])
            for k in methods[name]:
                methods[name][k].append(m[k])
        print(f"[outliers] ratio {ratio:.1f}: " + ", ".join(
            f"{k} P {v['precision'][-1]:.2f} R {v['recall'][-1]:.2f}" for k, v in methods.items()), flush=True)
    res = {"study": "outliers", "n": n, "trials": trials, "feat_noise": 1.0, "alpha": 0.5,
           "match_threshold": MATCH_THRESHOLD, "ratios": ratios, "methods": methods, "device": _device()}
    labels = {"pgmo": "PGMO (true s)", "pgmo_s_minus20": "PGMO (s - 20 %)", "pgmo_s_plus20": "PGMO (s + 20 %)",
              "fgmo": "FGMO (full GM)", "sinkhorn": "Sinkhorn on C^PQ (balanced)",
              "pot_partial": "POT exact partial FGW"}
    styles = {"pot_partial": dict(color="k", ls="--"), "pgmo_s_minus20": dict(alpha=0.6),
              "pgmo_s_plus20": dict(alpha=0.6)}
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for key, metric, title in ((0, "precision", "match precision"), (1, "recall", "match recall"),
                               (2, "outlier_mass", "plan mass on outlier rows / columns")):
        for name, vals in methods.items():
            ax[key].plot(ratios, vals[metric], marker="o", label=labels[name], **styles.get(name, {}))
        ax[key].set(xlabel="outlier ratio", title=title, ylim=(-0.02, 1.02))
    ax[0].legend(fontsize=7)
    fig.suptitle("Outliers: " + _subtitle(res), fontsize=9)
    return res, fig


def study_symmetry(n: int, trials: int, seed: int, quick: bool) -> tuple[dict, object]:
    group = 4 if quick else 8
    alphas = [0.0, 1.0] if quick else [0.0, 0.1, 0.3, 1.0, 3.0]
    weights = [0.0, 1.0] if quick else [0.0, 0.25, 1.0, 4.0]
    acc = {f"{w:g}": [] for w in weights}
    sink = []
    for a_i, alpha in enumerate(alphas):
        ds = [synthetic.make_symmetric_problem(n, group_size=group, outlier_frac=0.2, alpha=alpha,
                                               seed=seed + 100 * a_i + t) for t in range(trials)]
        for w in weights:
            plan = pgmo.solve_batch(_stack_pgmo(ds), PGMOConfig(gw_weight=w)).plan
            acc[f"{w:g}"].append(float(np.mean([synthetic.recovered_fraction(plan[t], ds[t]["match_of_col"])
                                                for t in range(trials)])))
        sp = _sinkhorn_batch(ds)
        sink.append(float(np.mean([synthetic.recovered_fraction(sp[t], ds[t]["match_of_col"]) for t in range(trials)])))
        print(f"[symmetry] alpha {alpha:g}: " + ", ".join(f"w {w} {v[-1]:.2f}" for w, v in acc.items())
              + f", sinkhorn {sink[-1]:.2f}", flush=True)
    res = {"study": "symmetry", "n": n, "trials": trials, "group_size": group, "outlier_frac": 0.2,
           "alphas": alphas, "gw_weights": weights, "pgmo_accuracy": acc, "sinkhorn_accuracy": sink,
           "chance": 1.0 / group, "device": _device()}
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    x = np.arange(len(alphas))
    for w, vals in acc.items():
        ax.plot(x, vals, marker="o", label=f"PGMO, GW weight {w}")
    ax.plot(x, sink, "k--", marker="s", label="Sinkhorn on C^PQ (features only)")
    ax.axhline(1.0 / group, color="grey", lw=0.8, ls=":", label=f"chance inside a group (1/{group})")
    ax.set_xticks(x, [f"{a:g}" for a in alphas])
    ax.set(xlabel="geometric weight alpha in C^P, C^Q", ylabel="inlier assignments recovered", ylim=(0, 1.02))
    ax.legend(fontsize=7)
    ax.set_title(f"Symmetry: features repeated on groups of {group} nodes\n" + _subtitle(res), fontsize=8)
    return res, fig


def study_convergence(n: int, trials: int, seed: int, quick: bool) -> tuple[dict, object]:
    k_max = 10 if quick else 60
    ds = [synthetic.make_pfgw_problem(n, 0.3, feat_noise=1.0, alpha=0.5, seed=seed + 7000 + t) for t in range(trials)]
    batch = _stack_pgmo(ds)
    base = PGMOConfig(gw_weight=1.0, num_outer=k_max)
    obj_pot = []  # POT's exact plan evaluated with our objective (gw_weight 1 = 2 x POT's fused objective)
    for t, d in enumerate(ds):
        g = _pot_partial(d)
        prob = pgmo.pgmo_problem(batch.cost_pq[t], batch.cost_p[t], batch.cost_q[t], float(d["s"]))
        obj_pot.append(float(pgmo.pgmo_objective(np.asarray(g, np.float32), prob, 1.0)))
    obj_pot = np.asarray(obj_pot)

    def gap_curve(cfg):
        out = pgmo.solve_batch(batch, cfg)
        objs = np.asarray(out.objectives)  # (trials, K): objective of the iterate entering each step
        gap = np.median((objs - obj_pot[:, None]) / np.abs(obj_pot[:, None]), axis=0)
        return gap.tolist(), float(np.median(np.asarray(out.pre_round_error)))

    eps_list = [0.03, 0.3] if quick else [0.01, 0.03, 0.1, 0.3]
    inner_list = [1, 3] if quick else [1, 3, 10]
    curves = {}
    for e in eps_list:
        curves[f"eps={e:g}, L=1"] = gap_curve(base.replace(epsilon=e))
    for L in inner_list[1:]:
        curves[f"eps=0.03, L={L}"] = gap_curve(base.replace(num_inner=L))
    curves["literal Alg. 1 (cold duals, no repair), eps=0.03, L=1"] = gap_curve(
        base.replace(warm_start=False, final_rounding=False))
    ks = [1, 5] if quick else [1, 2, 5, 10, 20, 50]
    feas = {"warm-started": [], "literal Alg. 1": []}
    for k in ks:
        for name, cfg in (("warm-started", base), ("literal Alg. 1", base.replace(warm_start=False,
                                                                                 final_rounding=False))):
            out = pgmo.solve_batch(batch, cfg.replace(num_outer=k))
            feas[name].append(float(np.median(np.asarray(out.pre_round_error))))
    res = {"study": "convergence", "n": n, "trials": trials, "outlier_frac": 0.3, "num_outer": k_max,
           "pot_objective_median": float(np.median(obj_pot)),
           "objective_gap": {k: v[0] for k, v in curves.items()},
           "final_pre_round_error": {k: v[1] for k, v in curves.items()},
           "feasibility_vs_K": {"K": ks, **feas}, "device": _device()}
    for k, (gap, err) in curves.items():
        print(f"[convergence] {k}: gap to POT after {k_max} steps {gap[-1]:+.4f}, marginal excess {err:.2e}",
              flush=True)
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    for k, (gap, _) in curves.items():
        ax[0].plot(np.arange(1, k_max + 1), gap, label=k, ls="--" if k.startswith("literal") else "-")
    ax[0].axhline(0.0, color="k", lw=0.8)
    ax[0].set(xlabel="outer iteration k", ylabel="(objective - POT exact) / |POT exact|, median",
              title="objective of the iterate entering step k")
    ax[0].set_yscale("symlog", linthresh=1e-3)
    ax[0].legend(fontsize=7)
    for name, vals in feas.items():
        ax[1].plot(ks, np.maximum(vals, 1e-8), marker="o", label=name)
    ax[1].set(xlabel="outer iterations K", ylabel="largest relative marginal excess (before repair)",
              xscale="log", yscale="log", title="feasibility (eps 0.03, L 1)")
    ax[1].legend(fontsize=8)
    fig.suptitle("Convergence: " + _subtitle(res), fontsize=9)
    return res, fig


def _timed(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` after a compiling call."""
    return median_times(fn, repeats)[0]


def study_scaling(n: int, trials: int, seed: int, quick: bool) -> tuple[dict, object]:
    cfg = PGMOConfig(gw_weight=1.0)
    sizes = [16, 32] if quick else [64, 128, 256, 512, 1024, 2048]
    pot_max = 32 if quick else 512
    have_ott = _ott_gw_seconds(None) is not None  # optional (the bench extra)
    by_n = {"N": sizes, "pgmo_s": [], "pot_partial_s": [], "ott_gw_s": []}
    for size in sizes:
        d = synthetic.make_pfgw_problem(size, 0.3, seed=seed + size)
        prob = pgmo.pgmo_problem(jnp.asarray(d["CPQ"]), jnp.asarray(d["C1"]), jnp.asarray(d["C2"]), float(d["s"]))
        by_n["pgmo_s"].append(_timed(lambda prob=prob: pgmo.solve(prob, cfg).plan, 1 if size >= 1024 else 3))
        if size <= pot_max:
            t = time.perf_counter()
            _pot_partial(d)
            by_n["pot_partial_s"].append(time.perf_counter() - t)
        else:
            by_n["pot_partial_s"].append(None)
        by_n["ott_gw_s"].append(_ott_gw_seconds(d) if have_ott and size <= 1024 else None)
        print(f"[scaling] N {size}: PGMO {by_n['pgmo_s'][-1]:.4f} s, POT {by_n['pot_partial_s'][-1]}, "
              f"ott GW {by_n['ott_gw_s'][-1]}", flush=True)
    batches = [1, 4] if quick else [1, 4, 16, 64, 256]
    bn = 16 if quick else 64
    by_b = {"N": bn, "B": batches, "vmap": [], "map": [], "split": [], "loop": []}
    for b in batches:
        ds = [synthetic.make_pfgw_problem(bn, 0.3, seed=seed + 9000 + t) for t in range(b)]
        stacked = _stack_pgmo(ds)
        for method in ("vmap", "map", "split"):
            by_b[method].append(_timed(lambda m=method, st=stacked: pgmo.solve_batch(st, cfg, method=m).plan, 3) / b)
        singles = [jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(b)]
        by_b["loop"].append(_timed(lambda s=singles: [pgmo.solve(p, cfg).plan for p in s], 3) / b)
        print(f"[scaling] B {b}: " + ", ".join(f"{m} {1000 * by_b[m][-1]:.2f} ms" for m in
                                               ("vmap", "map", "split", "loop")), flush=True)
    res = {"study": "scaling", "n": n, "trials": trials, "outlier_frac": 0.3, "config": {
        "num_outer": cfg.num_outer, "num_inner": cfg.num_inner}, "time_vs_n": by_n, "time_vs_batch": by_b,
        "ott_available": have_ott, "device": _device()}
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    for key, label in (("pgmo_s", "PGMO (jit, K 20, L 1)"), ("pot_partial_s", "POT exact partial FGW"),
                       ("ott_gw_s", "ott-jax GW (balanced)")):
        pts = [(x, y) for x, y in zip(sizes, by_n[key], strict=True) if y is not None]
        if pts:
            ax[0].plot(*zip(*pts, strict=True), marker="o", label=label)
    ax[0].set(xlabel="nodes N (= M)", ylabel="seconds per problem", xscale="log", yscale="log",
              title="one problem")
    ax[0].legend(fontsize=8)
    for m in ("vmap", "map", "split", "loop"):
        ax[1].plot(batches, [1000 * t for t in by_b[m]], marker="o", label=m)
    ax[1].set(xlabel="batch size B", ylabel="ms per problem", xscale="log", yscale="log",
              title=f"batched, N = {bn}")
    ax[1].legend(fontsize=8)
    dev = res["device"]
    fig.suptitle(f"Scaling: {dev['device_kind']} ({dev['platform']}, {dev['devices']} JAX devices)", fontsize=9)
    return res, fig


def _ott_gw_seconds(d) -> float | None:
    """ott-jax's entropic (balanced) GW on the problem's intra costs, seconds per solve after compilation; None
    when ott-jax is not installed or does not import (``d`` None: only that check, 0.0 when it imports)."""
    try:
        with warnings.catch_warnings():  # ott's jaxopt dependency warns that it is unmaintained
            warnings.simplefilter("ignore", DeprecationWarning)
            from ott.geometry import geometry
            from ott.problems.quadratic import quadratic_problem
            from ott.solvers.linear import sinkhorn as ott_sinkhorn
            from ott.solvers.quadratic import gromov_wasserstein
    except Exception:  # noqa: BLE001 - any import failure of an optional dependency means "not available"
        return None
    if d is None:
        return 0.0
    geom_x, geom_y = geometry.Geometry(cost_matrix=jnp.asarray(d["C1"])), geometry.Geometry(
        cost_matrix=jnp.asarray(d["C2"]))
    solver = gromov_wasserstein.GromovWasserstein(ott_sinkhorn.Sinkhorn(), epsilon=0.03, max_iterations=20)
    run = jax.jit(lambda: solver(quadratic_problem.QuadraticProblem(geom_x, geom_y)).matrix)
    return _timed(run, 3)


def study_gradients(n: int, trials: int, seed: int, quick: bool) -> tuple[dict, object]:
    eps_list = [0.1, 1.0] if quick else [0.01, 0.03, 0.1, 0.3, 1.0, 3.0]
    k_list = [5] if quick else [5, 10, 20, 40]
    size = 8 if quick else 16
    rng = np.random.default_rng(seed)
    rows = []
    with jax.enable_x64(True):
        d = synthetic.make_pfgw_problem(size, 0.3, seed=seed + 31)
        prob = pgmo.pgmo_problem(*(jnp.asarray(d[k], jnp.float64) for k in ("CPQ", "C1", "C2")), float(d["s"]))
        w = jnp.asarray(rng.normal(size=size))  # a random linear read-out of the row matching scores
        directions = [jnp.asarray(v / np.linalg.norm(v)) for v in rng.normal(size=(3, size, size))]
        for k in k_list:
            for e in eps_list:
                cfg = PGMOConfig(gw_weight=1.0, epsilon=e, num_outer=k, num_inner=1)

                def score(cpq, cfg=cfg):
                    return jnp.sum(w * pgmo.pgmo_solve(prob._replace(cost_pq=cpq), cfg).row_scores)

                f, grad = jax.jit(score), jax.jit(jax.grad(score))
                g = grad(prob.cost_pq)
                h = 1e-6
                errs = []
                for v in directions:
                    fd = float(f(prob.cost_pq + h * v) - f(prob.cost_pq - h * v)) / (2 * h)
                    an = float(jnp.sum(g * v))
                    errs.append(abs(an - fd) / max(abs(fd), abs(an), 1e-12))
                rows.append({"K": k, "epsilon": e, "grad_norm": float(jnp.linalg.norm(g)),
                             "fd_rel_error_max": max(errs)})
                print(f"[gradients] K {k} eps {e:g}: |grad| {rows[-1]['grad_norm']:.3g}, FD rel error "
                      f"{rows[-1]['fd_rel_error_max']:.1e}", flush=True)
    res = {"study": "gradients", "n": size, "trials": 1, "outlier_frac": 0.3, "fd_step": 1e-6,
           "dtype": "float64", "rows": rows, "device": _device()}
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    for k in k_list:
        sel = [r for r in rows if r["K"] == k]
        ax[0].plot([r["epsilon"] for r in sel], [r["grad_norm"] for r in sel], marker="o", label=f"K = {k}")
        ax[1].plot([r["epsilon"] for r in sel], [max(r["fd_rel_error_max"], 1e-16) for r in sel], marker="o",
                   label=f"K = {k}")
    ax[0].set(xlabel="epsilon (proximal weight)", ylabel="|d (w . row scores) / d C^PQ|", xscale="log",
              yscale="log", title="gradient norm of the matching scores")
    ax[1].set(xlabel="epsilon", ylabel="relative error vs central differences", xscale="log", yscale="log",
              title="unrolled gradient vs finite differences (float64)")
    for a in ax:
        a.legend(fontsize=8)
    fig.suptitle(f"Gradients: N = {size}, one problem, 3 random directions, "
                 f"{res['device']['device_kind']} ({res['device']['platform']})", fontsize=9)
    return res, fig


RUNNERS = {"outliers": study_outliers, "symmetry": study_symmetry, "convergence": study_convergence,
           "scaling": study_scaling, "gradients": study_gradients}


@command
def main(argv: list[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    check_output_dir(args.out, "--out")
    solvers.use_cpu_cores()  # one host device per core, for solve_batch(method="split") (no-op on accelerators)
    matplotlib.use("Agg")
    n = args.n or (16 if args.quick else 64)
    trials = args.trials or (2 if args.quick else 16)
    names = STUDIES if args.study == "all" else (args.study,)
    done = {}
    for name in names:
        t = time.perf_counter()
        res, fig = RUNNERS[name](n, trials, args.seed, args.quick)
        res["seconds"] = time.perf_counter() - t
        res["quick"] = args.quick
        _save(args.out, name, res, fig)
        print(f"[{name}] wrote {args.out / name}.json and .png in {res['seconds']:.0f} s", flush=True)
        done[name] = res
    return done


if __name__ == "__main__":
    main()
