#!/usr/bin/env bash
# The CPU recipe, one command from generated drives to the benchmark tables (docs/TRAINING.md):
#
#   scripts/models/cpu_recipe.sh FLEET OUT [dashflow-train options...]
#
# FLEET is a folder of drives made by `dashflow synth` (with its dashflow_synth.dbc). Builds the
# dataset at the recipe's resolution (pipelines/dataset.yaml into OUT/dataset), trains the recipe
# (scripts/models/cpu_recipe.yaml: both encoders on shuffled frames, their latents once, the
# heads' grid on whole clips of latents, into OUT/train), exports every model to ONNX, runs the
# benchmark on one cell of the grid (pipelines/bench_trained.yaml into OUT/bench:
# metrics/_report.json and _report.md), draws the loss figures (OUT/figures) and checks that the
# benchmark gives the training script's validation MSEs (scripts/models/agreement.py). Prints
# each step's time. Options after OUT go to the trainer (`--seed 2`, `--threads 2`, ...).
#
# Environment: DASHFLOW_SIZE (the resolution, default 96), RECIPE_CELL (the grid's cell the
# benchmark scores, default b1_lr1e-3), DASHFLOW (the dashflow binary, default
# target/release/dashflow, built when missing), DASHFLOW_WORKERS (the runs' workers).
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: scripts/models/cpu_recipe.sh FLEET OUT [dashflow-train options...]" >&2
  exit 2
fi
root="$(cd "$(dirname "$0")/../.." && pwd)"
fleet="$(cd "$1" && pwd)"
mkdir -p "$2"
out="$(cd "$2" && pwd)"
shift 2
size="${DASHFLOW_SIZE:-96}"
cell="${RECIPE_CELL:-b1_lr1e-3}"
dashflow="${DASHFLOW:-$root/target/release/dashflow}"
py="$root/.venv-train/bin/python"
workers=()
[ -n "${DASHFLOW_WORKERS:-}" ] && workers=(--workers "$DASHFLOW_WORKERS")
[ -f "$fleet/dashflow_synth.dbc" ] || { echo "error: $fleet: no dashflow_synth.dbc (not a fleet of dashflow synth)" >&2; exit 2; }
[ -x "$py" ] || { echo "error: $py missing (run scripts/setup.sh --train)" >&2; exit 2; }
if [ ! -x "$dashflow" ]; then
  (cd "$root" && cargo build --release --locked)
fi

ms() { echo $(($(date +%s%N) / 1000000)); }
seconds() { printf '%d.%d' $(($1 / 1000)) $((($1 % 1000) / 100)); }
start=$(ms)
step_start=$start
step() {
  local now
  now=$(ms)
  printf 'cpu_recipe: %-10s %8s s\n' "$1" "$(seconds $((now - step_start)))" | tee -a "$out/timings.txt"
  step_start=$now
}
: > "$out/timings.txt"

DASHFLOW_SYNTH="$fleet" DASHFLOW_OUT="$out/dataset" DASHFLOW_SIZE="$size" \
  "$dashflow" run "$root/pipelines/dataset.yaml" "${workers[@]}"
step dataset

"$py" -m dashflow_train --config "$root/scripts/models/cpu_recipe.yaml" --dataset "$out/dataset" --out "$out/train" "$@"
step train

DASHFLOW_SYNTH="$fleet" DASHFLOW_OUT="$out/bench" DASHFLOW_SIZE="$size" \
  DASHFLOW_FRAME_MODELS="$out/train/runs/frame_$cell/onnx" DASHFLOW_MODELS="$out/train/runs/pair_$cell/onnx" \
  "$dashflow" run "$root/pipelines/bench_trained.yaml" "${workers[@]}"
step benchmark

"$dashflow" stats "$out/train" --plot "$out/figures" > /dev/null
step figures

# The benchmark's validation MSEs against the training script's own (within 1 %).
"$py" "$root/scripts/models/agreement.py" "$out" --cell "$cell"

printf 'cpu_recipe: %-10s %8s s\n' total "$(seconds $(($(ms) - start)))" | tee -a "$out/timings.txt"
echo "benchmark: $out/bench/metrics/_report.md (the cell $cell of the grid); every cell's validation scores: $out/train/validation.json; figures: $out/figures"
