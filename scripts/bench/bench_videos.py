"""Generated H.264 clips for the video benchmark scripts (GStreamer's videotestsrc + openh264enc),
made once under target/bench-videos and reused: `path(w, h, seconds)` makes the clip if needed."""
import os, subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def path(w, h, seconds):
    p = os.path.join(ROOT, "target", "bench-videos", f"h264_{h}p_{seconds}s.mp4")
    if not os.path.exists(p):
        os.makedirs(os.path.dirname(p), exist_ok=True)
        desc = (f"videotestsrc num-buffers={seconds * 25} pattern=ball ! video/x-raw,width={w},height={h},framerate=25/1 "
                f"! videoconvert ! openh264enc bitrate={w * h * 4} ! h264parse ! mp4mux ! filesink location={p}")
        subprocess.run(["gst-launch-1.0", "-q"] + desc.split(" "), check=True, stderr=subprocess.DEVNULL)
    return p
