"""How ``gmonet_jax.register`` grows with the scans: seconds and peak memory against points per cloud.

    python -m experiments.bench_scaling --checkpoint indoor [--sizes 20000,100000,500000,2000000] \\
        [--json out.json] [--png out.png]

Each size runs in a fresh process (so its peak RSS is its own): the two clouds of a real pair (``--pair``, default
``../shared/data/3dmatch/7-scenes-redkitchen__4__6.npz``; without it a synthetic test pair) made that dense - every
point repeated with 4 mm of Gaussian jitter, as a denser scanner would see the same scene, or a random subset
below the pair's own size - then registered twice with ``--estimator`` (default lgr): the first call of the
process (compiles or reads the stored executables of a new shape class) and a warm one. Clouds over
``gmonet_jax.api.LARGE_INPUT_POINTS`` are voxel-downsampled by ``register`` itself, which says so; the table shows
the points it kept. Prints a table; ``--json`` writes the rows, ``--png`` plots time and memory against points.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from experiments.common import add_verbose_arg, comma_list, command, lazy, write_output
from gmonet_jax.paths import shared_data_dir

np = lazy("numpy")
plt = lazy("matplotlib.pyplot")

#: one size, in its own process: prints one JSON line
_CHILD = """
import json, resource, sys, time
import numpy as np
from gmonet_jax import register
from experiments.bench_scaling import dense_pair
n, pair, checkpoint, estimator = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
src, ref = dense_pair(pair, n)
times = []
for _ in range(2):
    t = time.perf_counter()
    res = register(src, ref, checkpoint=checkpoint, estimator=estimator)
    times.append(time.perf_counter() - t)
kept = [int(note.split(" to ")[1].split(" ")[0].replace(",", "")) for note in res.notes if "downsampled" in note]
print("ROW", json.dumps({"points": n, "first_s": times[0], "warm_s": times[1], "stages_warm": res.seconds,
                         "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
                         "kept": kept, "found": bool(res.found), "notes": res.notes}))
"""


def dense_pair(pair: str, n: int, seed: int = 0):
    """(src, ref) of ``pair`` (an npz pair file, or "" for the first synthetic 3DMatch-band test pair) with ``n``
    points each: repeated with 4 mm of jitter above the pair's size, a random subset below."""
    rng = np.random.default_rng(seed)
    if pair:
        d = np.load(pair)
        clouds = [np.asarray(d["src"], np.float64), np.asarray(d["ref"], np.float64)]
    else:
        from gmonet_jax.data import sources, synthetic

        s = sources.ThreeDMatchSource(synthetic.ensure_default_dataset(), "test", benchmark="3DMatch")[0]
        clouds = [np.asarray(s.src, np.float64), np.asarray(s.ref, np.float64)]
    out = []
    for p in clouds:
        if n <= len(p):
            out.append(p[rng.choice(len(p), n, replace=False)])
        else:
            q = np.repeat(p, -(-n // len(p)), axis=0)[:n]
            out.append(q + rng.normal(scale=0.004, size=q.shape))
    return out[0], out[1]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench_scaling", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="indoor", help="model (a shipped name, .npz or orbax folder; default "
                   "indoor)")
    p.add_argument("--estimator", choices=("lgr", "ransac"), default="lgr", help="default lgr")
    p.add_argument("--sizes", type=comma_list(int, "point counts"), default=(20_000, 100_000, 500_000, 2_000_000),
                   help="points per cloud (default 20000,100000,500000,2000000)")
    p.add_argument("--pair", type=Path, default=None, help="npz pair file (default: redkitchen 4-6 of the shared "
                   "data, else a synthetic test pair)")
    p.add_argument("--json", type=Path, help="write the rows here")
    p.add_argument("--png", type=Path, help="plot seconds and peak RSS against points here")
    add_verbose_arg(p)
    return p


def _run_size(n: int, pair: str, checkpoint: str, estimator: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, "-c", _CHILD, str(n), pair, checkpoint, estimator], env=env,
                         capture_output=True, text=True, timeout=3600)
    rows = [line[4:] for line in out.stdout.splitlines() if line.startswith("ROW ")]
    if out.returncode != 0 or not rows:
        raise SystemExit(f"size {n}: the child process failed (exit {out.returncode}): {out.stderr[-1500:]}")
    return json.loads(rows[0])


def table(rows: list[dict]) -> str:
    lines = ["| points per cloud | kept (src / ref) | first call (s) | warm call (s) | peak RSS (GB) | found |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        kept = " / ".join(f"{k:,}" for k in r["kept"]) or "all"
        lines.append(f"| {r['points']:,} | {kept} | {r['first_s']:.2f} | {r['warm_s']:.2f} | {r['peak_rss_gb']:.2f} "
                     f"| {r['found']} |")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    pts = [r["points"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(pts, [r["first_s"] for r in rows], "o-", label="first call of a process")
    a.plot(pts, [r["warm_s"] for r in rows], "s-", label="warm call")
    a.set(xscale="log", xlabel="points per cloud", ylabel="seconds", title="register time", ylim=(0, None))
    a.legend()
    b.plot(pts, [r["peak_rss_gb"] for r in rows], "o-")
    b.set(xscale="log", xlabel="points per cloud", ylabel="GB", title="peak RSS of the process", ylim=(0, None))
    fig.tight_layout()
    fig.savefig(path, dpi=110)


@command
def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    pair = args.pair
    if pair is None:
        shared = shared_data_dir()
        default = None if shared is None else shared / "3dmatch" / "7-scenes-redkitchen__4__6.npz"
        pair = default if default is not None and default.is_file() else None
    rows = []
    for n in args.sizes:
        rows.append(_run_size(n, str(pair or ""), args.checkpoint, args.estimator))
        print(f"[scaling] {n:,} points: first {rows[-1]['first_s']:.2f} s, warm {rows[-1]['warm_s']:.2f} s, "
              f"peak {rows[-1]['peak_rss_gb']:.2f} GB", flush=True)
    print(table(rows))
    if args.json:
        write_output(args.json, json.dumps({"pair": str(pair or "synthetic test pair 0"), "checkpoint":
                                            args.checkpoint, "estimator": args.estimator, "rows": rows}, indent=1),
                     "--json", results=True)
    if args.png:
        plot(rows, args.png)


if __name__ == "__main__":
    main()
