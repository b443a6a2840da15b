#!/usr/bin/env bash
# The main job on the shipped demo: set up, build, run pipelines/demo.yaml (three generated
# drives, one with bad input), and print where the dataset went.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked
./target/release/dashflow validate pipelines/demo.yaml
./target/release/dashflow run pipelines/demo.yaml "$@"
echo "dataset: $(pwd)/out/demo (read it with pyarrow.dataset.dataset('out/demo/kinematics', partitioning='hive'))"
