#!/usr/bin/env python3
"""Reading a fleet from object storage against reading it from a local folder, on one machine.

usage: scripts/bench/bench_store.py [--minutes 3,1,2] [--workers 2] [--runs 3] [--delta]

The fleet of bench_fleet.py's `x264` kind (drives of uneven length, one-minute files of the
shared highway clip at 1280 x 720, x264 at 8 Mbit/s with B-frames, made once under
target/bench-fleet) is uploaded to moto's S3 server on a loopback port (tests/py/s3_server.py;
the server's own port, not the counting proxy). The same frames pipeline (video_decode 256 x 256
at 5 fps into Parquet) runs over the local folder and over `s3://`, alternately, each into a
fresh output. With --delta, a third run reads the fleet from S3 and commits the frames to a
Delta table in S3 too (`format: delta`, `tables: s3://out/run-N`). Prints each run's wall time
and the ratios of the medians. The goal of issue 31: S3 within 10 % of local. DASHFLOW_EXE: the build to measure (default target/release/dashflow).
"""
import argparse, os, statistics, subprocess, sys, tempfile, time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_fleet  # noqa: E402

ROOT = bench_fleet.ROOT


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", default="3,1,2")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--delta", action="store_true")
    a = ap.parse_args()
    import boto3

    fleet = bench_fleet.x264_fleet([int(m) for m in a.minutes.split(",")])
    size = sum(os.path.getsize(f) for f in bench_fleet.files_of(fleet))
    with tempfile.TemporaryDirectory() as tmp:
        server = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "py", "s3_server.py")],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        _, _, port = server.stdout.readline().split()
        endpoint = f"http://127.0.0.1:{port}"
        env = dict(os.environ, AWS_ENDPOINT_URL=endpoint, AWS_ACCESS_KEY_ID="test", AWS_SECRET_ACCESS_KEY="test",
                   AWS_DEFAULT_REGION="us-east-1")
        s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key="test",
                          region_name="us-east-1")
        s3.create_bucket(Bucket="fleet")
        s3.create_bucket(Bucket="out")
        for f in bench_fleet.files_of(fleet):
            s3.upload_file(f, "fleet", "drives/" + os.path.relpath(f, fleet))
        sides = [("local", fleet, ""), ("s3", "s3://fleet/drives/", "")]
        if a.delta:
            sides.append(("delta", "s3://fleet/drives/", "  format: delta\n  tables: s3://out/run-{i}\n"))
        times = {side: [] for side, _, _ in sides}
        try:
            for i in range(a.runs):
                for side, drives, tables in sides:
                    out = os.path.join(tmp, f"out-{side}-{i}")
                    p = os.path.join(tmp, f"{side}.yaml")
                    open(p, "w").write(
                        f"drives:\n  path: {drives}\n  can: []\noutput:\n  path: {out}\n{tables.format(i=i)}stages:\n"
                        "  - id: frames\n    type: video_decode\n    fps: 5\n    width: 256\n    height: 256\n"
                        "  - id: sink\n    type: parquet_sink\n    table: video_frames\n")
                    t = time.monotonic()
                    subprocess.run([bench_fleet.EXE, "run", p, "--workers", str(a.workers)], check=True,
                                   capture_output=True, env=env)
                    times[side].append(time.monotonic() - t)
                    print(f"  run {i + 1} {side:5} {times[side][-1]:6.2f} s", flush=True)
        finally:
            server.stdin.close()
            server.wait()
        local, remote = statistics.median(times["local"]), statistics.median(times["s3"])
        print(f"{a.minutes} min of x264 720p (8 Mbit/s, {size / 2**20:.0f} MiB), {a.workers} workers, "
              f"{os.cpu_count()} cores: local {local:.2f} s, S3 {remote:.2f} s (median of {a.runs}): "
              f"S3 / local = {remote / local:.3f}")
        if a.delta:
            delta = statistics.median(times["delta"])
            print(f"  S3 in, Delta table in S3 out: {delta:.2f} s: / local = {delta / local:.3f}")


if __name__ == "__main__":
    main()
