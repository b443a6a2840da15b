#!/usr/bin/env bash
# The whole test suite (the README's test command; .ci/run runs exactly this): set-up, format
# and lint checks, docs, then every test. Tests that need ../shared/data skip when it is absent
# (and fail under CI); the training test needs the training environment, which the set-up makes.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh --train
cargo fmt --all -- --check
cargo clippy --locked --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --locked --no-deps
cargo test --locked --all-targets
cargo test --locked --doc
