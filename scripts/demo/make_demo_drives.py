#!/usr/bin/env python3
"""Writes the demo drives of pipelines/demo/ (deterministic): CAN frames encoded through
pipelines/demo/dashflow_demo.dbc by cantools, an encoder independent of dashflow.

usage: scripts/demo/make_demo_drives.py [OUT]   (default: pipelines/demo/drives)

drive_a: 40 s, libpanda/strym CSV, a lead car that appears, closes in and disappears.
drive_b: 30 s, candump log of a stop-and-go drive, no lead car.
drive_c: 20 s, strym CSV with a few malformed lines, plus a file that is not a CAN log.
"""
import math, os, random, sys
import cantools

HERE = os.path.dirname(os.path.abspath(__file__))
DBC = os.path.join(HERE, "..", "..", "pipelines", "demo", "dashflow_demo.dbc")
RATES = {"KINEMATICS": 80.0, "SPEED": 40.0, "DSU_CRUISE": 10.0, "BODY_MUX": 2.0}


def trajectory(t, kind):
    if kind == "stop_go":
        speed = max(0.0, 45.0 * math.sin(t / 6.0) ** 2 - 3.0)
        yaw = 0.0 if speed < 1 else 4.0 * math.sin(t / 3.0)
        return speed, yaw, None, None
    speed = 95.0 + 10.0 * math.sin(t / 9.0)
    yaw = 2.5 * math.sin(t / 4.0)
    if 8.0 <= t <= 32.0:
        dist = 60.0 - 1.6 * (t - 8.0)
        rel = -1.6  # m/s, closing in
        return speed, yaw, dist, rel
    return speed, yaw, None, None


def frames(db, seconds, kind, rng, t0):
    out = []
    for name, hz in RATES.items():
        msg = db.get_message_by_name(name)
        n = int(seconds * hz)
        for i in range(n):
            t = i / hz + rng.uniform(0, 0.002)
            speed, yaw, dist, rel = trajectory(t, kind)
            if name == "KINEMATICS":
                data = {"YAW_RATE": yaw, "ACCEL_X": 0.0}
            elif name == "SPEED":
                data = {"ENCODER": i % 256, "SPEED": speed, "CHECKSUM": (i * 7) % 256}
            elif name == "DSU_CRUISE":
                data = {"SET_SPEED": 100, "LEAD_DISTANCE": 252 if dist is None else round(dist),
                        "REL_SPEED": 0.0 if rel is None else rel}
            else:
                data = {"PAGE": i % 2, "OUTSIDE_TEMP": 11.5} if i % 2 == 0 else {"PAGE": 1, "ODOMETER": 12345.6 + t * speed / 3600}
            payload = msg.encode(data, scaling=True, strict=False)
            out.append((t0 + t, 0, msg.frame_id, payload))
    # background traffic the DBC does not know
    for i in range(int(seconds * 20)):
        out.append((t0 + i / 20.0, 1, 0x2C1, bytes(rng.randrange(256) for _ in range(8))))
    out.sort(key=lambda f: (f[0], f[2]))
    # the interface reads in bursts: several frames share one timestamp
    return [(round(t, 3), bus, fid, p) for t, bus, fid, p in out]


def write_strym(path, fr, bad_lines=()):
    with open(path, "w") as f:
        f.write("Time,Bus,MessageID,Message,MessageLength\n")
        for i, (t, bus, fid, p) in enumerate(fr):
            f.write(f"{t:.6f},{bus},{fid},{p.hex()},{len(p)}\n")
            if i in bad_lines:
                f.write(bad_lines[i] + "\n")


def write_candump(path, fr):
    with open(path, "w") as f:
        for t, bus, fid, p in fr:
            f.write(f"({t:.6f}) can{bus} {fid:03X}#{p.hex().upper()}\n")


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(HERE, "..", "..", "pipelines", "demo", "drives")
    db = cantools.database.load_file(DBC)
    rng = random.Random(20200203)
    for d in ("drive_a", "drive_b", "drive_c"):
        os.makedirs(os.path.join(out, d), exist_ok=True)
    write_strym(os.path.join(out, "drive_a", "can.csv"), frames(db, 40, "follow", rng, 1580765471.0))
    write_candump(os.path.join(out, "drive_b", "can.log"), frames(db, 30, "stop_go", rng, 1583178870.0))
    bad = {10: "1580000000.5,0,180,zz00000000000000,8", 20: "1580000000.6,0,180", 30: "not-a-time,0,36,0000000000000000,8",
           40: "1580000000.7,0,36,000000000000000000,8"}
    write_strym(os.path.join(out, "drive_c", "can.csv"), frames(db, 20, "follow", rng, 1580000000.0), bad)
    with open(os.path.join(out, "drive_c", "notes.csv"), "w") as f:
        f.write("driver,weather\nalice,rain\n")


if __name__ == "__main__":
    main()
