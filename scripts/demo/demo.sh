#!/usr/bin/env bash
# The main job on the shipped demo: set up, build, run pipelines/demo.yaml (three generated
# drives, one with bad input), then generate two drives with dashcam video and CAN logs
# (`dashflow synth`, with faults) and run pipelines/synth_drives.yaml and pipelines/dataset.yaml
# (the paper's training dataset: labelled 40 s clips, split and augmented) and
# pipelines/bench.yaml (the paper's benchmark: the reference models, random weights, scored
# against the CAN labels) and pipelines/events.yaml (driving events from CAN, scored against the
# generator's script) on them; then trains the CPU recipe (a smaller configuration) on
# generated drives with varied speed (scripts/models/cpu_recipe.sh, a few minutes on CPU) and benchmarks the
# trained models (pipelines/bench_trained.yaml, against the mean predictor), and prints where
# everything went. Arguments go to every run (for example --workers 2).
set -euo pipefail
cd "$(dirname "$0")/../.."
scripts/setup.sh --train
cargo build --release --locked
./target/release/dashflow validate pipelines/demo.yaml
./target/release/dashflow run pipelines/demo.yaml "$@"
echo "dataset: $(pwd)/out/demo (read it with pyarrow.dataset.dataset('out/demo/kinematics', partitioning='hive'))"
./target/release/dashflow synth out/synth --drives 4 --minutes 3 --seed 1 --faults
./target/release/dashflow run pipelines/synth_drives.yaml "$@"
echo "dataset: $(pwd)/out/synth_dataset (truth beside each drive in out/synth/drive_*/)"
./target/release/dashflow run pipelines/dataset.yaml "$@"
echo "dataset: $(pwd)/out/dataset (clips by split; frames/_dataset.json describes it; see the README's example)"
python3 scripts/models/make_models.py --out out/models --no-reference
./target/release/dashflow run pipelines/bench.yaml "$@"
echo "benchmark: $(pwd)/out/bench (predictions, metrics; metrics/_report.md is the paper-style table; the models' weights are random)"
./target/release/dashflow run pipelines/events.yaml "$@"
echo "events: $(pwd)/out/events (events; event_matches/_report.md scores them against the generator's script)"
# Models that learned: the CPU recipe (scripts/models/cpu_recipe.sh, docs/TRAINING.md) on 12
# generated drives of 1.5 minutes with varied speed, at 64 x 64 with narrower encoders so that
# the demo stays short (about 2 minutes on 2 cores): both encoders on shuffled
# frames, the heads on whole clips of their latents, every model exported and benchmarked.
./target/release/dashflow synth out/synth_train --drives 12 --minutes 1.5 --seed 26 --script varied --width 320 --height 180
DASHFLOW_SIZE=64 scripts/models/cpu_recipe.sh out/synth_train out/recipe \
  --channels 24 48 64 96 128 --extra 0 0 1 0 0 --encoder-epochs 10 --batch-sizes 1 --learning-rates 1e-3 --head-epochs 8 --seed 3
echo "trained: $(pwd)/out/recipe/train (losses.parquet, runs/*/onnx); figures: $(pwd)/out/recipe/figures; benchmark: $(pwd)/out/recipe/bench/metrics/_report.md (skill against the mean predictor)"
