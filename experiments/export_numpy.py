"""Export a checkpoint's parameters to a flat numpy ``.npz`` (``name -> array`` + the config as JSON).

    python -m experiments.export_numpy runs/train_3dmatch params.npz
    python -m experiments.export_numpy runs/train_3dmatch/checkpoints/latest/1200 params.npz

CKPT is a training workdir (its best checkpoint is used, else the newest periodic one), a
``checkpoints/{best,latest}`` folder or one step folder. Load the export with
``gmonet_jax.checkpoint.load_numpy(path) -> (params, config)``; ``gmonet_jax.model.gmonet.apply(params, batch,
config.model)`` then runs the network without orbax.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from experiments.common import add_verbose_arg, check_output_file, command, lazy

checkpoints = lazy("gmonet_jax.checkpoint")


@command
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.export_numpy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", type=Path, help="workdir, checkpoints/{best,latest} folder or step folder")
    p.add_argument("out", type=Path, help="output .npz file (written atomically)")
    add_verbose_arg(p)
    args = p.parse_args(argv)
    check_output_file(args.out, "OUT")
    params, cfg, meta = checkpoints.load_checkpoint_params(args.checkpoint)  # errors: one line, exit 2 (@command)
    path = checkpoints.export_numpy(params, cfg, args.out, extra_meta={"step": meta.get("step")})
    n = sum(v.size for v in checkpoints.flatten_params(params).values())
    print(f"wrote {path}: {len(checkpoints.flatten_params(params))} arrays, {n:,} parameters, preset {cfg.name!r}, "
          f"step {meta.get('step')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
