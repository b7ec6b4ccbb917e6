"""Import GeoTransformer's weights (a torch checkpoint, read without torch) as a gmonet_jax ``.npz`` export.

    python -m experiments.import_geotransformer geotransformer-3dmatch.pth.tar geotransformer_3dmatch.npz
    python -m experiments.import_geotransformer geotransformer-kitti.pth.tar gt_kitti.npz --preset geotransformer_kitti
    python -m experiments.import_geotransformer geotransformer-3dmatch.pth.tar gmonet_init.npz --preset 3dmatch

CKPT is a ``.pth`` / ``.pth.tar`` / ``.pt`` file as the reference implementation writes them (``{"model":
state_dict, ...}`` or a bare state_dict; zip or legacy format). It is read by a restricted unpickler: nothing in it
can run. The widths are read off the tensors; what shapes cannot tell (group-norm groups, heads, radii, voxel)
comes from --preset:

* ``geotransformer_3dmatch`` / ``geotransformer_kitti`` (default: by the number of stages, 4 or 5): the reference's
  own network - every tensor of the backbone, decoder and transformer is mapped (``ModelConfig.layout =
  "geotransformer"``: no overlap heads). Evaluate it with ``eval_3dmatch --checkpoint OUT.npz --preset
  geotransformer_3dmatch`` (``--preset checkpoint`` for another width).
* ``3dmatch`` / ``kitti`` (GMONet's layout): the encoder and the transformer come from the reference, GMONet's
  decoder and overlap head are freshly initialised (``--seed``); fine-tune it with ``train_3dmatch --init-from
  OUT.npz``.

OUT is the format of ``export_numpy`` (params + config JSON); the command lists every reference tensor it did not
map, with the reason (kernel points go into the config; biases that cancel are checked on shapes, and on the
reference fixtures by ``experiments.compare_reference``).

Nothing in CKPT is allocated on its word alone: the tensors' names and ranks are checked before any is read, and
the whole read must fit --max-gib (default 4 GiB; GeoTransformer's released models take about 0.2 GB).
The KITTI model's neighbour limits are not published (the reference calibrates them on its training data): the
export leaves ``data.neighbor_limits`` empty and the network calibrates them on the first pair it describes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.common import (
    add_override_args,
    add_verbose_arg,
    apply_overrides,
    check_output_file,
    command,
    lazy,
    nonneg_int,
    positive_float,
)
from gmonet_jax.config import get_config

checkpoints, reference = lazy("gmonet_jax.checkpoint"), lazy("gmonet_jax.reference")
torch_checkpoint = lazy("gmonet_jax.torch_checkpoint")
gmonet = lazy("gmonet_jax.model.gmonet")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.import_geotransformer", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path, help="GeoTransformer torch checkpoint (.pth, .pth.tar, .pt)")
    p.add_argument("out", type=Path, help="output .npz (export_numpy format, written atomically)")
    p.add_argument("--preset", default=None,
                   help="geotransformer_3dmatch | geotransformer_kitti (the reference's layout; default by the "
                        "number of stages) | 3dmatch | kitti (GMONet's layout: decoder and overlap head fresh)")
    p.add_argument("--key", default=None, help="entry of the checkpoint holding the state_dict (default: 'model', "
                   "'state_dict' or the object itself)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="initialisation seed of the fresh parameters (default 0)")
    p.add_argument("--max-gib", type=positive_float, default=None, metavar="GIB",
                   help="the most memory reading CKPT may take, in GiB (2**30 bytes; default 4): a file whose "
                        "tensors, storages or records declare more is refused before they are read")
    add_override_args(p)
    add_verbose_arg(p)
    return p


@command
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_output_file(args.out, "OUT")
    if args.out.suffix != ".npz":
        raise SystemExit(f"OUT {args.out}: the export must be a .npz file")
    max_bytes = torch_checkpoint.DEFAULT_MAX_BYTES if args.max_gib is None else int(args.max_gib * 2**30)
    source = str(args.checkpoint)
    # the tensors' names and ranks are checked before any of them is read
    sd = torch_checkpoint.load_state_dict(args.checkpoint, key=args.key, max_bytes=max_bytes,
                                          check=lambda infos: reference.check_state_dict_shapes(infos, source))
    name = args.preset
    if name is None:
        name = "geotransformer_kitti" if "backbone.encoder5_1.KPConv.weights" in sd else "geotransformer_3dmatch"
    try:
        preset = get_config(name)
    except ValueError as e:
        raise SystemExit(f"--preset: {e}") from None
    preset = apply_overrides(preset, args.overrides)
    cfg, params, report = reference.import_state_dict(sd, preset, layout=preset.model.layout, seed=args.seed,
                                                      source=str(args.checkpoint))
    m = cfg.model
    widths = [f"{f}: {getattr(preset.model, f)} -> {getattr(m, f)}" for f in
              ("init_dim", "encoder_channels", "hidden_dim", "output_dim", "fine_dim", "blocks")
              if getattr(preset.model, f) != getattr(m, f)]
    checkpoints.export_numpy(params, cfg, args.out, extra_meta={"imported_from": str(args.checkpoint),
                                                                "unused": report.unused, "fresh": report.fresh})
    print(f"{args.checkpoint}: {len(sd)} tensors; preset {cfg.name!r}, layout {m.layout!r}, {m.num_stages} stages, "
          f"{gmonet.param_count(params):,} parameters")
    if widths:
        print("widths read off the tensors differ from the preset's: " + "; ".join(widths)
              + " (evaluate with --preset checkpoint)")
    print(report.summary())
    if not cfg.data.neighbor_limits:
        print("data.neighbor_limits is empty (the reference calibrates them on its training data): the network "
              "calibrates them on the first pair it describes")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
