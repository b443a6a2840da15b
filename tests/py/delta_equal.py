"""Whether Delta tables equal a local run's Hive-partitioned Parquet tables, row for row: each
table read by polars (`pl.read_delta`, straight from the S3 server for an `s3://` root, with
the AWS_* environment), the local one by pyarrow and cast to the Delta table's types (unsigned
integers widened, timestamps in microseconds, fixed-size binaries and lists as plain ones).

usage: delta_equal.py LOCAL_OUT TABLES_ROOT TABLE...

Prints `TABLE: N rows equal` per table; exits 1 naming the first table that differs.
"""

import os
import sys

import polars as pl
import pyarrow.dataset as ds


def storage_options(root):
    if not root.startswith("s3://"):
        return None
    return {
        "AWS_ENDPOINT_URL": os.environ["AWS_ENDPOINT_URL"],
        "AWS_ACCESS_KEY_ID": os.environ.get("AWS_ACCESS_KEY_ID", "test"),
        "AWS_SECRET_ACCESS_KEY": os.environ.get("AWS_SECRET_ACCESS_KEY", "test"),
        "AWS_REGION": os.environ.get("AWS_DEFAULT_REGION", "us-east-1"),
        "AWS_ALLOW_HTTP": "true",
    }


def sorted_rows(df):
    keys = [c for c, t in df.schema.items() if not isinstance(t, (pl.List, pl.Array))]
    return df.sort(keys)


def main():
    local, root, tables = sys.argv[1], sys.argv[2].rstrip("/"), sys.argv[3:]
    for t in tables:
        delta = pl.read_delta(f"{root}/{t}", storage_options=storage_options(root))
        hive = pl.from_arrow(ds.dataset(os.path.join(local, t), format="parquet", partitioning="hive").to_table())
        if sorted(delta.columns) != sorted(hive.columns):
            print(f"{t}: columns {delta.columns} against {hive.columns}")
            sys.exit(1)
        hive = hive.select(delta.columns).cast(dict(delta.schema))
        a, b = sorted_rows(delta), sorted_rows(hive)
        if a.shape != b.shape or not a.equals(b):
            print(f"{t}: {a.shape} against {b.shape}, rows differ")
            sys.exit(1)
        print(f"{t}: {a.height} rows equal")


if __name__ == "__main__":
    main()
