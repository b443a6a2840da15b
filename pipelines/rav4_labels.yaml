# Label-only clips from CAN alone: the real 2019 Toyota RAV4 logs of the shared data folder (one
# drive per CSV, no video) decoded with strym's DBC, the five labels taken on a 5 fps grid of the
# CAN clock as `align` takes them for frames, and cut into the paper's 40 s windows (the 115 s
# `following` log makes exactly 2). Set DASHFLOW_DATA to another copy of the data folder,
# DASHFLOW_OUT to write elsewhere.
name: rav4_labels
drives:
  path: ${DASHFLOW_DATA:-../../shared/data}/can
  layout: files
  can: ["*.csv"]
output:
  path: ${DASHFLOW_OUT:-../out/rav4_labels}
stages:
  - id: read
    type: can_read
    format: strym_csv
  - id: decode
    type: can_decode
    dbc: ${DASHFLOW_DATA:-../../shared/data}/dbc/strym_toyota_rav4_2019.dbc
    kinematics:
      buses: [0]
      speed_kmh: { message: SPEED, signal: SPEED }
      yaw_rate_dps: { message: KINEMATICS, signal: YAW_RATE }
      lead_distance_m: { message: DSU_CRUISE, signal: LEAD_DISTANCE }
      lead_rel_speed_kmh: { message: DSU_CRUISE, signal: REL_SPEED }
      lead_present: { message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }
  - id: grid
    type: label_grid
    input: decode.kinematics
    fps: 5
  - id: split
    type: split
    input: grid.frames
    fractions: { train: 0.86, validation: 0.14 }
  - id: clip
    type: clip
    input: split
    seconds: 40
  - id: labels_sink
    type: parquet_sink
    input: clip.frames
    table: label_clips
    partition_by: split
    describe: true               # frames/_dataset.json: fps, shape, labels, splits, statistics
  - id: clips_sink
    type: parquet_sink
    input: clip.clips
    table: clips
    partition_by: split
  - id: grid_sink
    type: parquet_sink
    input: grid.frames
    table: labels
  - id: coverage_sink
    type: parquet_sink
    input: grid.coverage
    table: coverage
