# Driving events from the real 2019 Toyota RAV4 logs of the shared data folder (one drive per
# CSV, decoded with strym's DBC), found by the default rule set of events.yaml. The `following`
# log holds one stop in traffic (braking from 26 km/h to rest, 25 s at rest, pulling away to
# 46 km/h) and no turn. Set DASHFLOW_DATA to another copy of the data folder, DASHFLOW_OUT to
# write elsewhere.
name: rav4_events
drives:
  path: ${DASHFLOW_DATA:-../../shared/data}/can
  layout: files
  can: ["*.csv"]
output:
  path: ${DASHFLOW_OUT:-../out/rav4_events}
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
      lead_rel_speed_kmh: { message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }
      lead_present: { message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }
  - id: events
    type: events
    input: decode.kinematics
    rules_from: events.yaml
  - id: events_sink
    type: parquet_sink
    input: events
    table: events
  - id: kinematics_sink
    type: parquet_sink
    input: decode.kinematics
    table: kinematics
