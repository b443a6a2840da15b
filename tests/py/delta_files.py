"""A Delta table's files: the log's version, the files it names, and the Parquet files stored in
the table's folder that no version names (left by a commit that never happened, or replaced).

usage: delta_files.py TABLE_URL   (s3:// with the AWS_* environment, or a folder)

Prints `version: V`, `named: N`, `unnamed: M`, and `writers: W`: the processes that committed
(dashflow's `commitInfo` names its host and pid).
"""

import os
import sys

import deltalake

sys.path.insert(0, os.path.dirname(__file__))
from delta_equal import storage_options  # noqa: E402


def stored(url):
    if not url.startswith("s3://"):
        return {os.path.relpath(os.path.join(d, f), url) for d, _, fs in os.walk(url) for f in fs if f.endswith(".parquet")}
    import boto3

    bucket, _, prefix = url[5:].partition("/")
    s3 = boto3.client("s3", endpoint_url=os.environ["AWS_ENDPOINT_URL"], region_name="us-east-1",
                      aws_access_key_id="test", aws_secret_access_key="test")
    keys = set()
    for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix + "/"):
        keys.update(o["Key"][len(prefix) + 1:] for o in page.get("Contents", []) if o["Key"].endswith(".parquet"))
    return keys


def main():
    url = sys.argv[1].rstrip("/")
    t = deltalake.DeltaTable(url, storage_options=storage_options(url))
    named = {u[len(url) + 1:] if u.startswith(url) else u for u in t.file_uris()}
    print(f"version: {t.version()}")
    print(f"named: {len(named)}")
    print(f"unnamed: {len(stored(url) - named)}")
    writers = {c.get("dashflow.writer") for c in t.history() if c.get("dashflow.writer")}
    print(f"writers: {len(writers)}")


if __name__ == "__main__":
    main()
