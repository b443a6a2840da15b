#!/usr/bin/env python3
"""Independent read-back of a dashflow output folder with pyarrow.

usage: check_dataset.py OUT SCHEMAS_DIR
For every table folder in OUT: each Parquet file's schema must equal schemas/<kind>.json
(names, pyarrow type names, nullability; the kind is the file's `dashflow.kind` metadata, else
the folder name; a kind without a contract, such as a `select` stage's output, is only read),
the hive-partitioned dataset must read, and its row count must equal the run summary
(OUT/_dashflow_summary.json). Prints one line per table and exits non-zero on the first
mismatch.
"""
import json, os, sys
import pyarrow.dataset as ds
import pyarrow.parquet as pq


def main():
    out, schemas = sys.argv[1], sys.argv[2]
    summary = json.load(open(os.path.join(out, "_dashflow_summary.json")))
    tables = sorted(t for t in os.listdir(out) if os.path.isdir(os.path.join(out, t)) and not t.startswith((".", "_")))
    if not tables:
        sys.exit(f"no tables in {out}")
    for table in tables:
        files = []
        for root, dirs, names in os.walk(os.path.join(out, table)):
            dirs[:] = [d for d in dirs if not d.startswith(".")]
            files += [os.path.join(root, n) for n in names if n.endswith(".parquet")]
        if os.path.exists(os.path.join(out, table, "meta", "info.json")):
            print(f"{table}: a LeRobot export, not a table (tests/py/check_lerobot.py checks it)")
            continue
        kinds = set()
        for f in files:
            s = pq.read_schema(f)
            # The file's key-value metadata (pyarrow's schema metadata is the Arrow schema's).
            kind = (pq.ParquetFile(f).metadata.metadata or {}).get(b"dashflow.kind", table.encode()).decode()
            kinds.add(kind)
            path = os.path.join(schemas, f"{kind}.json")
            if not os.path.exists(path):
                continue
            contract = json.load(open(path))
            want = [(fl["name"], fl["type"], fl["nullable"]) for fl in contract["fields"]]
            got = [(fl.name, str(fl.type), fl.nullable) for fl in s]
            if got != want:
                sys.exit(f"{f}: schema {got} != contract {kind} {want}")
        dataset = ds.dataset(os.path.join(out, table), format="parquet", partitioning="hive")
        rows = dataset.count_rows()
        drives = sorted(set(dataset.to_table(columns=["drive"])["drive"].to_pylist())) if rows else []
        expected = summary["rows"].get(table, 0)
        if rows != expected:
            sys.exit(f"{table}: pyarrow reads {rows} rows, the run reported {expected}")
        known = sorted(k for k in kinds if os.path.exists(os.path.join(schemas, f"{k}.json")))
        print(f"{table}: {len(files)} files, {rows} rows, drives {drives}, schema ok against {known or 'no contract'}")


if __name__ == "__main__":
    main()
