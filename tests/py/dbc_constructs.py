#!/usr/bin/env python3
"""DBC constructs against cantools: writes a DBC that uses simple multiplexing, extended
multiplexing (SG_MUL_VAL_: a signal valid for several values and ranges of its switch, a
switch that is itself multiplexed, two independent switches in one message), long names
(SystemSignalLongSymbol, SystemMessageLongSymbol) and value tables (VAL_, read with
`choices: true` into a `label` column), and a CAN log of random payloads whose
switch values cover every value and range (and values no signal is mapped to); decodes it with
cantools 45; then checks dashflow's signals table against that, value for value.

usage: dbc_constructs.py make DIR      (writes DIR/constructs.dbc, DIR/drive/can.csv)
       dbc_constructs.py check DIR OUT (OUT: a dashflow run's output with a `can_signals` table)
"""

import random
import sys
from pathlib import Path

import cantools
import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds

LONG_SIGNAL = "Vehicle_Longitudinal_Acceleration_Filtered_Value"
LONG_MESSAGE = "Chassis_Dynamics_Status_Message_From_ESC"

DBC = f'''VERSION ""

NS_ :
  BA_DEF_
  SG_MUL_VAL_

BS_:

BU_: ECU

BO_ 100 SIMPLE: 8 ECU
 SG_ PAGE M : 0|8@1+ (1,0) [0|255] "" ECU
 SG_ P0 m0 : 8|16@1+ (0.5,-10) [0|0] "" ECU
 SG_ P1 m1 : 8|12@1- (1,0) [0|0] "" ECU
 SG_ ALWAYS : 63|8@0+ (1,0) [0|255] "" ECU

BO_ 200 EXTENDED: 8 ECU
 SG_ SW M : 0|4@1+ (1,0) [0|15] "" ECU
 SG_ X m1 : 8|8@1+ (1,0) [0|255] "" ECU
 SG_ Y m4 : 8|8@1- (0.25,0) [0|0] "" ECU
 SG_ SUB m2M : 4|4@1+ (1,0) [0|15] "" ECU
 SG_ P m0 : 16|16@1+ (0.1,0) [0|0] "" ECU
 SG_ Q m1 : 16|16@0+ (1,5) [0|0] "" ECU
 SG_ TAIL : 56|8@1+ (1,0) [0|255] "" ECU

BO_ 300 TWO_SWITCHES: 8 ECU
 SG_ MA M : 0|4@1+ (1,0) [0|15] "" ECU
 SG_ MB M : 4|4@1+ (1,0) [0|15] "" ECU
 SG_ A1 m0 : 8|8@1+ (1,0) [0|255] "" ECU
 SG_ A2 m2 : 16|8@1+ (1,0) [0|255] "" ECU
 SG_ B1 m3 : 24|8@1+ (1,0) [0|255] "" ECU

BO_ 400 Chassis_Dynamics_Status_Messa: 8 ECU
 SG_ Vehicle_Longitudinal_Accelerat : 0|16@1- (0.001,0) [-32|32] "m/s2" ECU
 SG_ SHORT : 16|8@1+ (1,0) [0|255] "" ECU

BA_DEF_ SG_ "SystemSignalLongSymbol" STRING ;
BA_DEF_ BO_ "SystemMessageLongSymbol" STRING ;
BA_DEF_DEF_ "SystemSignalLongSymbol" "";
BA_DEF_DEF_ "SystemMessageLongSymbol" "";
BA_ "SystemMessageLongSymbol" BO_ 400 "{LONG_MESSAGE}";
BA_ "SystemSignalLongSymbol" SG_ 400 Vehicle_Longitudinal_Accelerat "{LONG_SIGNAL}";

VAL_ 100 PAGE 0 "Engine" 1 "Brakes" ;
VAL_ 200 Y -4 "Minus_one" 0 "Zero" 8 "Two" ;
VAL_ 400 Vehicle_Longitudinal_Accelerat 0 "At_rest" ;

SG_MUL_VAL_ 200 X SW 1-1, 3-3, 7-9;
SG_MUL_VAL_ 200 Y SW 4-6;
SG_MUL_VAL_ 200 SUB SW 2-2;
SG_MUL_VAL_ 200 P SUB 0-0;
SG_MUL_VAL_ 200 Q SUB 1-5;
SG_MUL_VAL_ 300 A1 MA 0-1;
SG_MUL_VAL_ 300 A2 MA 2-2;
SG_MUL_VAL_ 300 B1 MB 3-3, 10-12;
'''

# Switch values each frame of a message takes, in turn: every mapped value and range end, and
# values no signal is mapped to.
VALUES = {
    100: [("PAGE", 0, 8, [0, 1, 2])],
    200: [("SW", 0, 4, list(range(16))), ("SUB", 4, 4, list(range(16)))],
    300: [("MA", 0, 4, list(range(16))), ("MB", 4, 4, list(range(16)))],
    400: [],
}


def make(d: Path) -> None:
    (d / "drive").mkdir(parents=True, exist_ok=True)
    (d / "constructs.dbc").write_text(DBC)
    rng = random.Random(7)
    lines = ["Time,Bus,MessageID,Message,MessageLength"]
    t = 1_600_000_000.0
    for i in range(6000):
        mid = [100, 200, 300, 400][i % 4]
        p = bytearray(rng.getrandbits(8) for _ in range(8))
        # Every combination of the message's switch values, in turn (a mixed-radix counter).
        k = i // 4
        for _name, start, size, values in VALUES[mid]:
            v = values[k % len(values)]
            k //= len(values)
            for b in range(size):
                bit = start + b
                p[bit // 8] = (p[bit // 8] & ~(1 << (bit % 8))) | (((v >> b) & 1) << (bit % 8))
        t += 0.001
        lines.append(f"{t:.6f},0,{mid},{p.hex()},8")
    (d / "drive" / "can.csv").write_text("\n".join(lines) + "\n")


def check(d: Path, out: Path) -> None:
    db = cantools.database.load_file(str(d / "constructs.dbc"))
    names = {m.frame_id: m.name for m in db.messages}
    assert names[400] == LONG_MESSAGE, names
    want, labels = {}, {}
    rejected = 0
    for line in (d / "drive" / "can.csv").read_text().splitlines()[1:]:
        t, _bus, mid, data, _n = line.split(",")
        m = db.get_message_by_frame_id(int(mid))
        try:
            vals = m.decode(bytes.fromhex(data), decode_choices=False, scaling=True, allow_truncated=True)
        except cantools.database.errors.DecodeError:
            rejected += 1
            continue
        named = m.decode(bytes.fromhex(data), decode_choices=True, scaling=True, allow_truncated=True)
        for s, v in vals.items():
            want[(round(float(t), 6), m.name, s)] = float(v)
            n = named[s]
            labels[(round(float(t), 6), m.name, s)] = n.name if hasattr(n, "name") else None
    t = ds.dataset(out / "can_signals", partitioning="hive").to_table()
    t = t.cast(pa.schema([pa.field(f.name, pa.int64() if pa.types.is_timestamp(f.type) else (pa.string() if pa.types.is_dictionary(f.type) else f.type)) for f in t.schema]))
    got, got_labels = {}, {}
    for r in t.to_pylist():
        got[(round(r["time"] / 1e9, 6), r["message"], r["signal"])] = r["value"]
        got_labels[(round(r["time"] / 1e9, 6), r["message"], r["signal"])] = r.get("label")
    # Frames cantools rejects (a switch value no signal is mapped to) keep their plain signals in
    # dashflow; compare only the frames cantools decodes.
    decoded_times = {k[0] for k in want}
    mine = {k: v for k, v in got.items() if k[0] in decoded_times}
    missing = sorted(set(want) - set(mine))
    extra = sorted(set(mine) - set(want))
    wrong = [(k, want[k], mine[k]) for k in want if k in mine and not np.isclose(want[k], mine[k], rtol=0, atol=1e-9)]
    per_signal = {}
    for k in want:
        per_signal[(k[1], k[2])] = per_signal.get((k[1], k[2]), 0) + 1
    print(f"{len(want)} values of {len(decoded_times)} frames compared ({rejected} frames cantools rejects: a switch value nothing is mapped to)")
    for (m, s), n in sorted(per_signal.items()):
        print(f"  {m}.{s}: {n}")
    assert not missing and not extra and not wrong, (missing[:5], extra[:5], wrong[:5])
    bad_labels = [(k, labels[k], got_labels[k]) for k in want if labels[k] != got_labels[k]]
    named = sum(1 for k in want if labels[k] is not None)
    print(f"{named} values named by a value table, every label equal to cantools' decode_choices")
    assert named > 100 and not bad_labels, bad_labels[:5]
    assert (LONG_MESSAGE, LONG_SIGNAL) in per_signal
    print("every value equals cantools'")


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(Path(sys.argv[2]))
    else:
        check(Path(sys.argv[2]), Path(sys.argv[3]))
