# The demo job: three generated drives (pipelines/demo/drives, made by
# scripts/demo/make_demo_drives.py through the project's own DBC) decoded into the long signals
# table and the kinematics table. drive_c has malformed lines and a file that is not a CAN log:
# both are reported in the quarantine table while everything else is written.
name: demo
drives:
  path: demo/drives
  can: ["*.csv", "*.log"]
output:
  path: ${DASHFLOW_OUT:-../out/demo}
stages:
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    dbc: demo/dashflow_demo.dbc
    kinematics:
      buses: [0]
      speed_kmh: { message: SPEED, signal: SPEED }                # kph in the DBC
      yaw_rate_dps: { message: KINEMATICS, signal: YAW_RATE }     # deg/s
      lead_distance_m: { message: DSU_CRUISE, signal: LEAD_DISTANCE }
      lead_rel_speed_kmh: { message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }
      lead_present: { message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }
  - id: signals
    type: parquet_sink
    input: decode.signals
    table: can_signals
  - id: kinematics
    type: parquet_sink
    input: decode.kinematics
    table: kinematics
