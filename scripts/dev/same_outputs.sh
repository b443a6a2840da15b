#!/usr/bin/env bash
# Runs the demo's pipelines with the dashflow of two revisions on the same inputs and compares
# their outputs byte for byte: every table's Parquet files, the reports and descriptions beside
# them, the quarantine, the statistics. The run summaries are compared without their wall times
# and rates; the manifests (input files' modification times, written per run) are left out.
#
# usage: scripts/dev/same_outputs.sh REV_BEFORE [REV_AFTER]   (REV_AFTER: the working tree)
#
# Each revision runs with its own pipeline files; a run that fails shows as missing files.
#
# Both builds share this checkout's target folder, so only the dashflow crate is compiled again.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
before="$1"
after="${2:-}"
work="$(mktemp -d "${TMPDIR:-/tmp}/same_outputs.XXXXXX")"
trap 'git -C "$root" worktree remove --force "$work/src-before" >/dev/null 2>&1 || true; [ -n "$after" ] && git -C "$root" worktree remove --force "$work/src-after" >/dev/null 2>&1 || true' EXIT

build() { # REV DEST_BINARY
  local src
  if [ -z "$1" ]; then src="$root"; else src="$work/src-$3"; git -C "$root" worktree add --detach "$src" "$1" >/dev/null; fi
  (cd "$src" && CARGO_TARGET_DIR="$root/target" cargo build --quiet --bin dashflow)
  cp "$root/target/debug/dashflow" "$2"
  # Each revision runs its own pipeline files (copied to one path when it runs, so that paths
  # in messages are the same).
  cp -r "$src/pipelines" "$work/pipelines-$3"
}
build "$before" "$work/dashflow-before" before
build "$after" "$work/dashflow-after" after

# The inputs, made once: the demo's own drives, and generated drives with video and faults.
"$work/dashflow-after" synth "$work/synth" --drives 3 --minutes 1.5 --seed 1 --faults --width 320 --height 180 >/dev/null
for side in before after; do
  exe="$work/dashflow-$side"
  rm -rf "$work/pipelines" && cp -r "$work/pipelines-$side" "$work/pipelines"
  DASHFLOW_OUT="$work/out-$side/demo" "$exe" run "$work/pipelines/demo.yaml" >/dev/null || true
  for p in synth_drives dataset events; do
    DASHFLOW_SYNTH="$work/synth" DASHFLOW_OUT="$work/out-$side/$p" "$exe" run "$work/pipelines/$p.yaml" >/dev/null || true
  done
done
cd "$work"
list() { (cd "out-$1" && find . -type f ! -path '*/_manifest/*' ! -name '.dashflow.lock' | sort); }
# A summary without what differs from run to run: wall time, rates, the temporary folder's name.
# A top-level field that is zero or empty counts as absent: since the stages report their own
# fields, a pipeline without a stage of a kind has none of its fields, where it had zeros.
timeless() { python3 -c 'import json,sys; d=json.load(open(sys.argv[1])); [d.pop(k,None) for k in ("wall_s","rows_per_s","notes")]; d={k:v for k,v in d.items() if v not in (0,{},[])}; print(json.dumps(d,sort_keys=True))' "$1"; }
if ! diff <(list before) <(list after); then
  echo "the two revisions wrote different files"; exit 1
fi
files=$(list after | wc -l)
differ=0
while read -r f; do
  case "$f" in
    */_dashflow_summary.json) same=$([ "$(timeless "out-before/$f")" = "$(timeless "out-after/$f")" ] && echo y || echo n) ;;
    *) same=$(cmp -s "out-before/$f" "out-after/$f" && echo y || echo n) ;;
  esac
  if [ "$same" = n ]; then echo "differs: $f"; differ=$((differ + 1)); fi
done < <(list after)
for side in before after; do
  echo "$side: $(find "out-$side" -name '*.parquet' | wc -l) Parquet files, $(find "out-$side" -name '*.parquet' -path '*clips*' | wc -l) of clips"
done
echo "$files files compared, $differ differ (before: ${before}, after: ${after:-working tree})"
[ "$differ" -eq 0 ]
