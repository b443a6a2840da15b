# Decodes the real 2019 Toyota RAV4 logs of the shared data folder (one drive per CSV) with
# strym's DBC into the signals and kinematics tables. Set DASHFLOW_DATA to another copy of the
# data folder, DASHFLOW_OUT to write elsewhere.
name: rav4_can
drives:
  path: ${DASHFLOW_DATA:-../../shared/data}/can
  layout: files
  can: ["*.csv"]
output:
  path: ${DASHFLOW_OUT:-../out/rav4_can}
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
  - id: signals
    type: parquet_sink
    input: decode.signals
    table: can_signals
  - id: kinematics
    type: parquet_sink
    input: decode.kinematics
    table: kinematics
