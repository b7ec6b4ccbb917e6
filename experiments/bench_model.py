"""Benchmark the GMONet network on one real 3DMatch pair: compile, forward, train step, peak RSS.

    python -m experiments.bench_model [--preset 3dmatch] [--pair PATH.npz] [--repeats 3] [--json OUT.json]

The batch comes from the data pipeline (``gmonet_jax.data.loader.make_batch``, evaluation mode: no
augmentation). ``train_step_s`` is forward + a simple loss over every head + backward + an Adam update of
the network alone (the GMONet solvers are measured elsewhere). Reference figures (GeoTransformer's
3DMatch model, PyTorch 2.13 CPU, 2 threads, same pair) are printed alongside.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time
from pathlib import Path

from experiments.common import add_pair_arg, add_verbose_arg, command, lazy, median_times, pair_file, positive_int
from gmonet_jax.config import get_config
from gmonet_jax.errors import InputError

reference = lazy("gmonet_jax.reference")
data_batch, loader = lazy("gmonet_jax.data.batch"), lazy("gmonet_jax.data.loader")
sources = lazy("gmonet_jax.data.sources")
attention, backbone = lazy("gmonet_jax.model.attention"), lazy("gmonet_jax.model.backbone")
gmonet = lazy("gmonet_jax.model.gmonet")
train_loop = lazy("gmonet_jax.train.loop")
jax, jnp, np = lazy("jax"), lazy("jax.numpy"), lazy("numpy")
optax = lazy("optax")


#: the reference's figures printed beside ours without ``--reference-json``: bench_reference's medians of the two
#: rounds of docs/benchmarks.md's "Network" window (PyTorch 2.13 CPU, 2 threads, this machine kind)
REFERENCE = {"forward_s": 13.18, "backbone_s": 3.36, "transformer_s": 9.20, "train_step_s": 20.8,
             "peak_rss_gb": 5.46, "param_count": 9_829_377}


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # Linux: KiB


def _timed(fn, *args, repeats: int) -> float:
    """Median seconds of ``fn(*args)`` (the caller has compiled it)."""
    return median_times(lambda: fn(*args), repeats, warm_up=False)[0]


def load_batch(pair_path: Path, cfg, tight: bool = True):
    """The pair as a Batch. ``tight``: budgets from ``calibrate_budget_ladder`` on this pair (what a run on a
    dataset gets from its calibrated ladder); otherwise the preset's default ladder, whose coarse budget can
    be ~2x the real superpoint count (the coarse level costs O(budget^2))."""
    d = np.load(pair_path)
    sample = data_batch.PairSample(src=d["src"], ref=d["ref"], transform=np.asarray(d["transform"], np.float64),
                        meta={"index": 0, "scene": pair_path.stem, "src_id": 0, "ref_id": 0})
    data_cfg = cfg.data
    if tight:
        data_cfg = data_cfg.replace(budget_ladder=loader.calibrate_budget_ladder(sources.ListSource([sample]), data_cfg,
                                                                                 training=False))
    return loader.make_batch(sample, data_cfg, training=False, seed=0)


def simple_loss(out, batch):
    """Touches every head: fine/coarse overlap BCE against the batch labels + a feature agreement term."""
    def bce(logits, labels, mask):
        ll = jax.nn.softplus(logits) - labels * logits
        return jnp.sum(jnp.where(mask, ll, 0.0)) / jnp.maximum(jnp.sum(mask), 1)

    c_lab = jnp.stack([jnp.max(batch.patch_overlap, axis=1), jnp.max(batch.patch_overlap, axis=0)]) > 0.1
    sim = out.coarse_feats[0] @ out.coarse_feats[1].T  # (Nc, Nc)
    feat = -jnp.sum(jnp.where(batch.patch_overlap > 0.1, sim, 0.0)) / jnp.maximum(
        jnp.sum(batch.patch_overlap > 0.1), 1)
    fine_sim = jnp.sum(out.fine_feats[0, batch.corr[:, 0] % out.fine_feats.shape[1]]
                       * out.fine_feats[1, batch.corr[:, 1] % out.fine_feats.shape[1]], axis=-1)
    fine = -jnp.sum(jnp.where(batch.corr_mask, fine_sim, 0.0)) / jnp.maximum(jnp.sum(batch.corr_mask), 1)
    return (bce(out.fine_overlap_logits, batch.fine_overlap, out.fine_mask)
            + bce(out.coarse_overlap_logits, c_lab.astype(jnp.float32), out.coarse_mask) + feat + fine)


def _decoder_timings(params, batch, mc, skips, coarse, repeats: int) -> dict:
    """The decoder's forward time from its own input (``decoder_s``) and that of its last layer alone
    (``decoder_last_layer_s``: nearest upsampling to the fine level + skip concat + unary; with the paper's
    layout the level-0 layer). ``skips``, ``coarse``: the encoder's and the transformer's outputs."""
    cl, fl = mc.num_stages - 1, mc.fine_level
    c_mask = backbone.level_masks(batch)[cl]
    dec_in = jax.jit(lambda p, c, s: gmonet.decoder_input(p, c, s, c_mask, mc)[0])(params, coarse, skips)

    def with_taps(p, x, s, b):
        taps: dict = {}
        return backbone.decoder(p["decoder"], x, s, b, mc, taps), taps

    dec = jax.jit(with_taps)
    taps = dec(params, dec_in, skips, batch)[1]
    prev = taps[f"dec{fl + 1}"] if fl + 1 < cl else dec_in  # the last layer's input
    last = jax.jit(lambda p, x, s, b: backbone.decoder_layer(p["decoder"][f"dec{fl}"], x, s, b, fl, mc, relu=False))
    last(params, prev, skips[fl], batch)
    return {"decoder_s": _timed(dec, params, dec_in, skips, batch, repeats=repeats),
            "decoder_last_layer_s": _timed(last, params, prev, skips[fl], batch, repeats=repeats)}


def run(preset: str, pair_path: Path, repeats: int, tight: bool = True, import_state_dict: bool = False) -> dict:
    """Forward / train-step timings of ``preset`` on one pair. ``import_state_dict``: the params come from a
    GeoTransformer state_dict with the real key names and shapes (random values) through the converter."""
    cfg = get_config(preset)
    mc = cfg.model
    t = time.perf_counter()
    batch = load_batch(pair_path, cfg, tight)
    data_s = time.perf_counter() - t
    batch = jax.device_put(batch)
    params = gmonet.init(jax.random.key(0), batch, mc)
    imported = {}
    if import_state_dict:
        sd = reference.synthetic_state_dict(cfg)
        t = time.perf_counter()
        cfg_i, params, report = reference.import_state_dict(sd, cfg)
        imported = {"state_dict_tensors": len(sd), "import_s": time.perf_counter() - t,
                    "mapped": len(report.mapped), "unused": len(report.unused)}
        mc = cfg_i.model
        params = jax.device_put(params)
    fl = mc.fine_level
    res = {"preset": preset, "pair": pair_path.stem, "lengths": batch.lengths.tolist(), **imported,
           "fine_level": fl, "fine_points": int(batch.lengths[0, fl]), "fine_dim": mc.fine_dim,
           "budget": [int(p.shape[1]) for p in batch.points], "tight_budget": tight,
           "param_count": gmonet.param_count(params),
           "data_s": data_s}

    t, c = time.perf_counter(), time.process_time()
    fwd = jax.jit(gmonet.apply, static_argnums=2).lower(params, batch, mc).compile()
    res["compile_s"], res["compile_cpu_s"] = time.perf_counter() - t, time.process_time() - c
    res["forward_s"] = _timed(fwd, params, batch, repeats=repeats)

    # the two halves of the forward pass, separately (the reference reports the same split)
    enc = jax.jit(lambda p, b: backbone.encoder(p["encoder"], b, mc))
    feats = enc(params, batch)
    res["backbone_encoder_s"] = _timed(enc, params, batch, repeats=repeats)
    cl = mc.num_stages - 1
    tr = jax.jit(lambda p, b, f: attention.transformer(p["transformer"], b.points[cl], f, b.lengths[:, cl], mc))
    coarse = tr(params, batch, feats[cl])
    res["transformer_s"] = _timed(tr, params, batch, feats[cl], repeats=repeats)

    res.update(_decoder_timings(params, batch, mc, feats, coarse, repeats))

    opt = optax.adam(cfg.train.learning_rate)
    opt_state = opt.init(params)

    def step(p, s, b):
        loss, g = jax.value_and_grad(lambda q: simple_loss(gmonet.apply(q, b, mc), b))(p)
        upd, s = opt.update(g, s, p)
        return optax.apply_updates(p, upd), s, loss

    t, c = time.perf_counter(), time.process_time()
    train = jax.jit(step, donate_argnums=(0, 1)).lower(params, opt_state, batch).compile()
    res["train_compile_s"], res["train_compile_cpu_s"] = time.perf_counter() - t, time.process_time() - c
    train_loop.release_host_memory()  # as the training loop does after a compile
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        params, opt_state, loss = train(params, opt_state, batch)
        jax.block_until_ready(loss)
        times.append(time.perf_counter() - t)
    res["train_step_s"] = statistics.median(times)
    res["loss"] = float(loss)
    res["peak_rss_gb"] = _peak_rss_gb()
    res["load_average"] = os.getloadavg()[0]  # the machine may be shared: wall times scale with the load
    return res


@command
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_model", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="3dmatch", help="config preset (default 3dmatch)")
    add_pair_arg(ap)
    ap.add_argument("--repeats", type=positive_int, default=3, help="timed calls per measurement (median; default 3)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--import-state-dict", action="store_true",
                    help="take the params from a GeoTransformer state_dict with the real key names and shapes "
                         "(random values) through gmonet_jax.reference.import_state_dict (use with --preset "
                         "geotransformer_3dmatch: the reference's own network at full width)")
    ap.add_argument("--reference-json", type=Path, default=None, metavar="PATH",
                    help="the reference column from this bench_reference JSON (a run of the same window; default: "
                         "the figures of docs/benchmarks.md)")
    ap.add_argument("--default-ladder", action="store_true",
                    help="pad to the preset's default budget ladder instead of a ladder calibrated on the pair")
    add_verbose_arg(ap)
    args = ap.parse_args(argv)
    reference = REFERENCE
    if args.reference_json is not None:
        try:
            reference = {k: json.loads(args.reference_json.read_text())[k] for k in REFERENCE}
        except (OSError, ValueError, KeyError) as e:
            raise InputError(f"--reference-json {args.reference_json}: not a bench_reference result ({e})") from None
    pair = pair_file(args.pair)
    res = run(args.preset, pair, args.repeats, tight=not args.default_ladder,
              import_state_dict=args.import_state_dict)
    print(f"pair {res['pair']}  preset {res['preset']}  lengths {res['lengths']}  budget {res['budget']}")
    if "import_s" in res:
        print(f"params imported from a {res['state_dict_tensors']}-tensor GeoTransformer state_dict in "
              f"{res['import_s']:.2f} s ({res['mapped']} mapped, {res['unused']} unused)")
    print(f"{'metric':<22}{'gmonet_jax':>12}{'reference':>12}")
    for key in ("compile_s", "compile_cpu_s", "train_compile_s", "train_compile_cpu_s", "forward_s",
                "backbone_encoder_s", "transformer_s", "decoder_s", "decoder_last_layer_s", "train_step_s",
                "peak_rss_gb", "param_count", "fine_level", "fine_points", "fine_dim", "load_average"):
        ref = {"backbone_encoder_s": reference["backbone_s"]}.get(key, reference.get(key, ""))
        val = res[key]
        print(f"{key:<22}{val:>12.3f}{ref!s:>12}" if isinstance(val, float) else f"{key:<22}{val:>12}{ref!s:>12}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
