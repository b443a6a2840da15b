# The paper's training dataset from a folder of drives: each drive's dashcam frames put on the CAN
# clock and labelled with the five attributes interpolated from CAN, cut into 40 s clips of
# 200 frames (256 x 256 at 5 fps) inside the spans where both exist, split by drive into train
# and validation (86 / 14, close to the paper's 15.5 h / 2.5 h), and the training clips
# augmented with horizontal flips and time reversal. Reads generated drives (`dashflow synth`,
# whose camera offsets `synth.json` records) from DASHFLOW_SYNTH; see the README's walkthrough.
name: dataset
drives:
  path: ${DASHFLOW_SYNTH:-../out/synth}
  can: ["can.csv", "can.log"]
output:
  path: ${DASHFLOW_OUT:-../out/dataset}
stages:
  # CAN logs -> the sparse kinematics table (a row per CAN frame that carries a label).
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    dbc: ${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc
    kinematics:
      buses: [0]
      speed_kmh: { message: SPEED, signal: SPEED }
      yaw_rate_dps: { message: KINEMATICS, signal: YAW_RATE }
      lead_distance_m: { message: DSU_CRUISE, signal: LEAD_DISTANCE }
      lead_rel_speed_kmh: { message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }
      lead_present: { message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }
  # Dashcam files -> 256 x 256 RGB frames at 5 fps (the paper's input).
  - id: frames
    type: video_decode
    fps: 5
    width: ${DASHFLOW_SIZE:-256}      # DASHFLOW_SIZE=128: what scripts/models/train.py trains on a CPU
    height: ${DASHFLOW_SIZE:-256}
  # Each frame on the CAN clock (time minus the camera's offset, here from each drive's
  # synth.json; a real fleet writes `camera_offset_ns` into drive.json, sets camera_offset_s,
  # or has it estimated from the data with `offset: auto`, see the README), with the five
  # labels at that instant; a coverage and an alignment row per drive.
  - id: align
    type: align
    inputs: { frames: frames, kinematics: decode.kinematics }
    offset_file: synth.json
    gap_periods: 5               # no label across more than 5 of its message periods
    rel_speed_class_kmh: 2.0     # closing / steady / opening
  # Whole drives into train and validation, drawn from a hash of the drive id.
  - id: split
    type: split
    input: align.frames
    fractions: { train: 0.86, validation: 0.14 }
  # 40 s windows of consecutive labelled frames; a gap in video or CAN ends a block.
  - id: clip
    type: clip
    input: split
    seconds: 40
  # The paper's augmentations, on the training clips only.
  - id: augment
    type: augment
    inputs: { frames: clip.frames, clips: clip.clips }
    flip: true
    reverse: true
    splits: [train]
  - id: frames_sink
    type: parquet_sink
    input: augment.frames
    table: frames
    partition_by: split
    describe: true               # frames/_dataset.json: fps, shape, labels, splits, statistics
  - id: clips_sink
    type: parquet_sink
    input: augment.clips
    table: clips
    partition_by: split
  - id: coverage_sink
    type: parquet_sink
    input: align.coverage
    table: coverage
  - id: alignment_sink
    type: parquet_sink
    input: align.alignment
    table: alignment
