#!/usr/bin/env bash
# The paper preset on one GPU (issue 16): training seconds per sequence and peak memory over a
# few hundred steps, then a plan's seconds and memory, each as one JSON line, with the machine.
# Run from the repository root on a machine whose python3 holds torch with CUDA (the package
# is read from the tree: no install, no ROS).  Results go to stdout and, when set, to $OUT.
#   scripts/gpu_check.sh [STEPS]      (default 200 training steps at batch 8)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-200}
DIR=${OUT:-/tmp/gpu_check}
mkdir -p "$DIR"
export PYTHONPATH=. PYTHONUNBUFFERED=1
FEP="python3 -m fep_language_robot.cli"
python3 - <<'PY' | tee "$DIR/machine.json"
import json, platform, torch
assert torch.cuda.is_available(), 'no CUDA device: this check is for a GPU machine'
p = torch.cuda.get_device_properties(0)
print(json.dumps({'gpu': p.name, 'memory_gib': round(p.total_memory / 2 ** 30, 1),
                  'torch': torch.__version__, 'cpu': platform.processor() or platform.machine()}))
PY
for dtype in float32 bfloat16; do
  $FEP bench train --preset paper --batch 8 --steps "$STEPS" --set product_dtype=$dtype --json \
    | tee "$DIR/train_$dtype.json"
done
$FEP bench plan --preset paper --device cuda --repeats 5 --json | tee "$DIR/plan.json"
