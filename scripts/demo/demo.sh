#!/usr/bin/env bash
# The main job on the shipped demo: set up, build, run pipelines/demo.yaml (three generated
# drives, one with bad input), then generate two drives with dashcam video and CAN logs
# (`dashflow synth`, with faults) and run pipelines/synth_drives.yaml and pipelines/dataset.yaml
# (the paper's training dataset: labelled 40 s clips, split and augmented) and
# pipelines/bench.yaml (the paper's benchmark: the reference models, random weights, scored
# against the CAN labels) and pipelines/events.yaml (driving events from CAN, scored against the
# generator's script) on them; then trains a small configuration of the paper's models on
# generated drives with varied speed (scripts/models/train.py, a few minutes on CPU) and benchmarks the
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
# Models that learned: a small configuration of the paper's encoder and heads (and the two-frame
# variant) trained on 12 generated drives with varied speed at 64 x 64 (about 3 minutes on 2
# cores), then benchmarked.
./target/release/dashflow synth out/synth_train --drives 12 --minutes 1.5 --seed 26 --script varied --width 320 --height 180
DASHFLOW_SYNTH=$PWD/out/synth_train DASHFLOW_OUT=$PWD/out/dataset_train DASHFLOW_SIZE=64 ./target/release/dashflow run pipelines/dataset.yaml "$@"
cat > out/train_demo.json <<'JSON'
{"encoders": ["frame", "pair"], "batch_sizes": [16], "learning_rates": [0.002], "epochs": 26, "schedule": "cosine",
 "channels": [3, 8, 16, 16, 32, 48], "blocks": [1, 1, 1, 2, 1, 1], "hidden": 64, "window": 10, "seed": 3}
JSON
.venv-train/bin/python scripts/models/train.py --config out/train_demo.json --dataset out/dataset_train --out out/train
DASHFLOW_SYNTH=$PWD/out/synth_train DASHFLOW_OUT=$PWD/out/bench_trained DASHFLOW_SIZE=64 \
  DASHFLOW_FRAME_MODELS=$PWD/out/train/runs/frame_b16_lr2e-3/onnx DASHFLOW_MODELS=$PWD/out/train/runs/pair_b16_lr2e-3/onnx \
  ./target/release/dashflow run pipelines/bench_trained.yaml "$@"
./target/release/dashflow stats out/train --plot out/train/figures > /dev/null
echo "trained: $(pwd)/out/train (losses.parquet, figures/, runs/*/onnx); benchmark: $(pwd)/out/bench_trained/metrics/_report.md (skill against the mean predictor)"
