#!/usr/bin/env bash
# The main job on the shipped demo: set up, build, run pipelines/demo.yaml (three generated
# drives, one with bad input), then generate two drives with dashcam video and CAN logs
# (`dashflow synth`, with faults) and run pipelines/synth_drives.yaml and pipelines/dataset.yaml
# (the paper's training dataset: labelled 40 s clips, split and augmented) and
# pipelines/bench.yaml (the paper's benchmark: the reference models, random weights, scored
# against the CAN labels) and pipelines/events.yaml (driving events from CAN, scored against the
# generator's script) on them, and print where the datasets went. Arguments go to every run (for example --workers 2).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked
./target/release/dashflow validate pipelines/demo.yaml
./target/release/dashflow run pipelines/demo.yaml "$@"
echo "dataset: $(pwd)/out/demo (read it with pyarrow.dataset.dataset('out/demo/kinematics', partitioning='hive'))"
./target/release/dashflow synth out/synth --drives 4 --minutes 3 --seed 1 --faults
./target/release/dashflow run pipelines/synth_drives.yaml "$@"
echo "dataset: $(pwd)/out/synth_dataset (truth beside each drive in out/synth/drive_*/)"
./target/release/dashflow run pipelines/dataset.yaml "$@"
echo "dataset: $(pwd)/out/dataset (clips by split; frames/_dataset.json describes it; see the README's example)"
python3 scripts/make_models.py --out out/models --no-reference
./target/release/dashflow run pipelines/bench.yaml "$@"
echo "benchmark: $(pwd)/out/bench (predictions, metrics; metrics/_report.md is the paper-style table; the models' weights are random)"
./target/release/dashflow run pipelines/events.yaml "$@"
echo "events: $(pwd)/out/events (events; event_matches/_report.md scores them against the generator's script)"
