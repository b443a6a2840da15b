#!/usr/bin/env python3
"""A video in object storage: copied whole to a local spool and decoded from the copy (what
dashflow does), against decoded straight from the server by ranged HTTP reads (GStreamer's own
`souphttpsrc`, seeking as `qtdemux` asks), on one machine.

usage: scripts/bench/bench_ranged.py [--minutes 3] [--runs 3]

The file is a drive of bench_fleet.py's `x264` kind (the shared highway clip at 1280 x 720,
x264 at 8 Mbit/s with B-frames, one-minute files joined into one MP4 of --minutes whose index,
the `moov` box, is at the end), uploaded to moto's S3 server on a loopback port behind the
counting proxy (tests/py/s3_server.py). Both sides decode it with the same GStreamer chain to
256 x 256 RGB at 5 fps into a fakesink:
  spool   GET the object to a local file (boto3), then `filesrc ! qtdemux ! ...`;
  ranged  `souphttpsrc location=http://server/bucket/key ! qtdemux ! ...`.
Prints each run's wall time, the median per side, and the GET requests and bytes the proxy
served per side against the object's size.
"""
import argparse, json, os, statistics, subprocess, sys, tempfile, time, urllib.request

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_fleet  # noqa: E402

ROOT = bench_fleet.ROOT
CHAIN = ("qtdemux ! h264parse ! avdec_h264 ! videorate ! videoscale ! videoconvert ! "
         "video/x-raw,format=RGB,width=256,height=256,framerate=5/1 ! fakesink sync=false")


def moov_at_end(path):
    """Whether the file's top-level `moov` box comes after its `mdat`."""
    order = []
    with open(path, "rb") as f:
        while True:
            head = f.read(8)
            if len(head) < 8:
                break
            size, kind = int.from_bytes(head[:4], "big"), head[4:].decode("latin1")
            if size == 1:
                size = int.from_bytes(f.read(8), "big") - 8
            order.append(kind)
            f.seek(size - 8, 1)
    return order.index("moov") > order.index("mdat")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    import boto3

    fleet = bench_fleet.x264_fleet([a.minutes])
    with tempfile.TemporaryDirectory() as tmp:
        one = os.path.join(tmp, "drive.mp4")
        files = sorted(bench_fleet.files_of(fleet))
        listing = os.path.join(tmp, "files.txt")
        open(listing, "w").write("".join(f"file '{f}'\n" for f in files if f.endswith(".mp4")))
        bench_fleet.sh(["ffmpeg", "-v", "error", "-f", "concat", "-safe", "0", "-i", listing, "-c", "copy", one])
        size = os.path.getsize(one)
        server = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "py", "s3_server.py")],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        _, port, _ = server.stdout.readline().split()
        endpoint = f"http://127.0.0.1:{port}"
        s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="test", aws_secret_access_key="test",
                          region_name="us-east-1")
        s3.create_bucket(Bucket="fleet")
        s3.upload_file(one, "fleet", "drive/front.mp4")
        stats = lambda: json.load(urllib.request.urlopen(f"{endpoint}/__stats")).get("/fleet/drive/front.mp4", {})
        times = {"spool": [], "ranged": []}
        served = {"spool": [0, 0], "ranged": [0, 0]}
        try:
            for i in range(a.runs):
                for side in ("spool", "ranged"):
                    before = stats()
                    t = time.monotonic()
                    if side == "spool":
                        copy = os.path.join(tmp, "spool.mp4")
                        s3.download_file("fleet", "drive/front.mp4", copy)
                        src = f"filesrc location={copy}"
                    else:
                        src = f"souphttpsrc location={endpoint}/fleet/drive/front.mp4"
                    bench_fleet.sh(["gst-launch-1.0", "-q"] + f"{src} ! {CHAIN}".split())
                    times[side].append(time.monotonic() - t)
                    after = stats()
                    served[side][0] += after.get("gets", 0) - before.get("gets", 0)
                    served[side][1] += after.get("bytes", 0) - before.get("bytes", 0)
                    print(f"  run {i + 1} {side:6} {times[side][-1]:6.2f} s", flush=True)
        finally:
            server.stdin.close()
            server.wait()
        print(f"{a.minutes} min of x264 720p (8 Mbit/s), one MP4 of {size / 2**20:.0f} MiB, moov at the "
              f"{'end' if moov_at_end(one) else 'start'}, {os.cpu_count()} cores:")
        for side in ("spool", "ranged"):
            gets, nbytes = served[side]
            print(f"  {side:6} median {statistics.median(times[side]):6.2f} s; per run {gets / a.runs:.0f} GETs, "
                  f"{nbytes / a.runs / size:.3f} x the object's size")
        print(f"  ranged / spool = {statistics.median(times['ranged']) / statistics.median(times['spool']):.3f}")


if __name__ == "__main__":
    main()
