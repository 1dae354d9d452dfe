#!/usr/bin/env bash
# The paper's configuration on one GPU, JAX against the PyTorch twin on the same card, one run.
#
#   bin/gpu_bench.sh [OUT_DIR]          # default OUT_DIR: benchmarks/results/gpu
#   SMOKE=1 bin/gpu_bench.sh /tmp/x     # the same script on the CPU with tiny sizes (a check)
#
# Needs: pip install -e '.[gpu]' torch (a CUDA build of torch). For each batch (64, 256) and
# compute dtype (float32; bfloat16 = bf16 compute, float32 parameters and loss) it runs
# benchmarks/train_step.py at 224x224, six heads, width 64, with the eager and the
# torch.compile twin and the measured matmul peak at that dtype, writes one JSON per case and
# prints samples/s, model FLOP utilisation and the targets of issue 6: JAX bf16 >= 1.5x torch
# eager, and >= 40% of the card's measured bf16 matmul rate.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-benchmarks/results/gpu}
mkdir -p "$OUT"

if [[ "${SMOKE:-0}" == 1 ]]; then
  DEVICE=cpu SIZE=32 WIDTH=8 BATCHES=(4) EXTRA=(--decoder 16,8 --rounds 1 --repeats 1)
else
  DEVICE=gpu SIZE=224 WIDTH=64 BATCHES=(64 256) EXTRA=(--rounds 2 --repeats 5)
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv > "$OUT/nvidia-smi.csv"
  cat "$OUT/nvidia-smi.csv"
  # Let JAX take what it needs rather than 75% up front: the twin shares the card.
  export XLA_PYTHON_CLIENT_PREALLOCATE=false
fi

for batch in "${BATCHES[@]}"; do
  for dtype in float32 bfloat16; do
    echo "== ${SIZE}x${SIZE}, batch ${batch}, ${dtype}"
    python benchmarks/train_step.py --device "$DEVICE" --size "$SIZE" --width "$WIDTH" --batch "$batch" \
      --dtype "$dtype" --torch --torch-compile --peak "${EXTRA[@]}" --json "$OUT/train_step_${SIZE}_b${batch}_${dtype}.json"
  done
done

python - "$OUT" <<'EOF'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
print("\nbatch  dtype     jax s/s  torch s/s  compile s/s  jax/torch  jax MFU  targets")
for path in sorted(out.glob("train_step_*.json")):
    p = json.loads(path.read_text())
    c = p["config"]
    ratio, mfu = p["ratio"], p["jax"].get("mfu", float("nan"))
    verdict = ""
    if c["dtype"] == "bfloat16":
        verdict = f"x{'>=' if ratio >= 1.5 else '<'}1.5 {'ok' if ratio >= 1.5 else 'MISS'}, MFU {'ok' if mfu >= 0.4 else 'MISS'}"
    print(f"{c['batch']:5d}  {c['dtype']:8s}  {p['jax']['samples_per_s']:7.1f}  {p['torch']['samples_per_s']:9.1f}  "
          f"{p['torch_compile']['samples_per_s']:11.1f}  {ratio:9.2f}  {mfu:7.1%}  {verdict}")
EOF
