#!/usr/bin/env python3
"""The Rust functions of src/ longer than a screen (80 lines by default), longest first, and
whether a comment just above says why (a line with "long:" in the doc or comment lines right
above the `fn`).

usage: scripts/dev/long_functions.py [--lines 80] [--unexplained]
"""
import re, sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def functions(path: Path):
    lines = path.read_text().split("\n")
    for i, line in enumerate(lines):
        m = re.match(r"^(\s*)(?:pub(?:\([a-z]+\))? )?(?:const )?(?:async )?(?:unsafe )?fn (\w+)", line)
        if not m or line.rstrip().endswith(";"):
            continue
        indent = m.group(1)
        # The end: the first line after it that is the indent followed by "}".
        for j in range(i + 1, len(lines)):
            if lines[j] == indent + "}":
                break
            if lines[j].startswith(indent + "fn ") or (lines[j] and not lines[j].startswith(indent) and lines[j].strip()):
                j = None
                break
        else:
            j = None
        if j is None:
            continue
        above = []
        k = i - 1
        while k >= 0 and re.match(r"^\s*(///|//|#\[)", lines[k]):
            above.append(lines[k])
            k -= 1
        why = any("long:" in a for a in above)
        yield m.group(2), i + 1, j - i + 1, why


def main() -> None:
    limit = int(sys.argv[sys.argv.index("--lines") + 1]) if "--lines" in sys.argv else 80
    rows = []
    for p in sorted((ROOT / "src").rglob("*.rs")):
        for name, line, n, why in functions(p):
            if n > limit:
                rows.append((n, f"{p.relative_to(ROOT)}:{line}", name, why))
    rows.sort(reverse=True)
    for n, at, name, why in rows:
        if "--unexplained" in sys.argv and why:
            continue
        print(f"{n:5} {at:<40} {name}{'  (says why)' if why else ''}")
    print(f"{len(rows)} functions over {limit} lines, {sum(1 for r in rows if not r[3])} without a reason")


if __name__ == "__main__":
    main()
