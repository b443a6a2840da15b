#!/usr/bin/env python3
"""Loads a dashflow LeRobot export with LeRobot itself and prints one sample.

usage: scripts/models/load_lerobot.py OUT/lerobot [EPISODE]

Needs the `lerobot` package (0.4.4 is the newest that installs on Python 3.11 and reads the v3.0
layout; with torch it takes about 8 GB, so install it in a virtual environment outside the
repository):

    python3 -m venv ~/lerobot-venv && ~/lerobot-venv/bin/pip install lerobot==0.4.4
    ~/lerobot-venv/bin/python scripts/models/load_lerobot.py out/dataset/lerobot
"""
import sys

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main():
    root = sys.argv[1]
    ds = LeRobotDataset("dashflow/export", root=root)
    print(f"{ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps; features {list(ds.features)}")
    ep = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    start = ds.meta.episodes[ep]["dataset_from_index"]
    for i in (start, start + 1):
        item = ds[i]
        print(f"index {i}: episode {int(item['episode_index'])} frame {int(item['frame_index'])} "
              f"timestamp {float(item['timestamp']):.3f} s, can_time_ns {int(item['can_time_ns'])}, "
              f"image {tuple(item['observation.images.front'].shape)}, state {item['observation.state'].tolist()}, "
              f"lead_present {bool(item['observation.lead_present'])}, task {item['task']!r}")


if __name__ == "__main__":
    main()
