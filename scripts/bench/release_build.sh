#!/usr/bin/env bash
# The first release build of a revision, as on a fresh machine: a clean target folder (the
# crates' sources already downloaded), `cargo build --release --locked --timings`, then its wall
# time, the sum of the units' times and the biggest units from cargo's timing report.
#
# usage: scripts/bench/release_build.sh [REV] [TARGET]   (default: the working tree, a temporary
#        target folder; a TARGET given is kept, for later incremental builds)
#
# Run it with nothing else on the machine: the units share its cores.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
rev="${1:-}"
work="$(mktemp -d "${TMPDIR:-/tmp}/release_build.XXXXXX")"
target="${2:-$work/target}"
src="$root"
if [ -n "$rev" ]; then
  src="$work/src"
  git -C "$root" worktree add --detach "$src" "$rev" >/dev/null
  trap 'git -C "$root" worktree remove --force "$src" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
else
  trap 'rm -rf "$work"' EXIT
fi
cd "$src"
start=$(date +%s)
CARGO_TARGET_DIR="$target" cargo build --release --locked --timings >"$work/build.log" 2>&1 || { tail -20 "$work/build.log"; exit 1; }
end=$(date +%s)
echo "revision ${rev:-working tree} ($(git -C "$src" rev-parse --short HEAD)$([ -z "$rev" ] && ! git -C "$src" diff --quiet && echo ', modified')): $(nproc) cores, wall $((end - start)) s"
grep -E "Finished" "$work/build.log"
python3 - "$target/cargo-timings/cargo-timing.html" <<'PY'
import json, re, sys
html = open(sys.argv[1]).read()
units = json.loads(re.search(r"const UNIT_DATA = (\[.*?\]);\n", html, re.S).group(1))
units.sort(key=lambda u: -u["duration"])
print(f"{len(units)} units, {sum(u['duration'] for u in units):.0f} s of unit time in all; the biggest:")
for u in units[:15]:
    what = f" ({u['target'].strip()})" if u.get("target", "").strip() else ""
    print(f"  {u['duration']:6.1f} s  {u['name']} {u['version']}{what}")
PY
