#!/usr/bin/env bash
# GPU figures beside the paper's Table IV, in one command (about 3-5 minutes on an H100-class GPU):
#
#   bash scripts/gpu_bench.sh [OUT.json]            # default: gpu_bench.json
#   WHEELS=/path/to/wheels bash scripts/gpu_bench.sh  # offline machine: install jax[cuda12] from a wheel folder
#   LGR_CHECKPOINT=cpu_demo.npz bash scripts/gpu_bench.sh  # also LGR per pair, loop vs vmap (experiments.bench_lgr)
#                                                     # on the real pairs of shared/data/3dmatch with that model
#
# Makes (or reuses) a venv in .venv-gpu with the package and jax[cuda12], checks that JAX sees a GPU, then
# measures on the real pair shared/data/3dmatch/7-scenes-redkitchen__0__1 with the 3dmatch preset:
# the network's forward pass and training step (experiments.bench_model: backbone, transformer = the
# paper's "attention layer", decoder), and the full training step with and without each solver
# (experiments.bench_train --per-solver: PGMO and FGMO forward + backward per pair). Writes one JSON with
# the device kind, every figure and the paper's (Table IV, TITAN RTX: attention 60 ms, PGMO 150 ms, FGMO 90 ms).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-gpu_bench.json}
VENV=${GPU_VENV:-.venv-gpu}
PY=${PYTHON:-python3}
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
if ! "$VENV/bin/python" -c 'import jax, sys; sys.exit(0 if jax.default_backend() == "gpu" else 1)' 2>/dev/null; then
  echo "[gpu_bench] installing jax[cuda12] and the package into $VENV"
  if [ -n "${WHEELS:-}" ]; then
    "$VENV/bin/python" -m pip install -q --no-index --find-links "$WHEELS" -e . 'jax[cuda12]'
  else
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -c constraints.txt -e . && "$VENV/bin/python" -m pip install -q 'jax[cuda12]'
  fi
fi
"$VENV/bin/python" -c 'import jax, sys; b = jax.default_backend(); print("[gpu_bench] JAX backend:", b, jax.devices()[0].device_kind); sys.exit(0 if b == "gpu" else 3)' \
  || { echo "[gpu_bench] no GPU visible to JAX (see above); nothing measured" >&2; exit 3; }
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # the peak-memory figure is then the real use
"$VENV/bin/python" -m experiments.bench_model --preset 3dmatch --repeats 10 --json "$TMP/model.json"
"$VENV/bin/python" -m experiments.bench_train --preset 3dmatch --repeats 10 --per-solver --json "$TMP/train.json"
if [ -n "${LGR_CHECKPOINT:-}" ]; then
  PAIRS=$("$VENV/bin/python" -c 'from gmonet_jax.paths import shared_data_dir as d; print(d() / "3dmatch")')
  "$VENV/bin/python" -m experiments.bench_lgr --checkpoint "$LGR_CHECKPOINT" --pairs "$PAIRS" --batch 16 \
    --json "$TMP/lgr.json"
fi
"$VENV/bin/python" - "$TMP/model.json" "$TMP/train.json" "$OUT" "$TMP/lgr.json" <<'EOF'
import json, os, sys
model, step = (json.load(open(p)) for p in sys.argv[1:3])
lgr = json.load(open(sys.argv[4])) if os.path.exists(sys.argv[4]) else None
ms = lambda s: round(1000 * s, 1)
res = {
    "device": step["devices"], "preset": model["preset"], "pair": model["pair"],
    "fine_level": model["fine_level"], "fine_points": model["fine_points"], "fine_dim": model["fine_dim"],
    "ms": {"forward": ms(model["forward_s"]), "encoder": ms(model["backbone_encoder_s"]),
           "attention": ms(model["transformer_s"]), "decoder": ms(model["decoder_s"]),
           "network_train_step": ms(model["train_step_s"]), "full_train_step": ms(step["variants"]["full"]["step_s"]),
           "pgmo": ms(step["pgmo_s"]), "fgmo": ms(step["fgmo_s"])},
    "paper_table_iv_ms": {"device": "TITAN RTX", "attention": 60, "pgmo": 150, "fgmo": 90},
    "bench_model": model, "bench_train": step,
}
if lgr is not None:
    res["ms"].update(lgr_loop_per_pair=ms(lgr["loop_s_per_pair"]), lgr_vmap_per_pair=ms(lgr["vmap_s_per_pair"]))
    res["bench_lgr"] = lgr
json.dump(res, open(sys.argv[3], "w"), indent=1)
print(f"[gpu_bench] {res['device']}: " + ", ".join(f"{k} {v} ms" for k, v in res["ms"].items()))
print(f"[gpu_bench] paper (TITAN RTX): attention 60 ms, PGMO 150 ms, FGMO 90 ms -> {sys.argv[3]}")
EOF
