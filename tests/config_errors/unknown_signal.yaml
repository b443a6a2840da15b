drives:
  path: ../../pipelines/demo/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    dbc: ../../pipelines/demo/dashflow_demo.dbc
    kinematics:
      speed_kmh: { message: SPEED, signal: SPED }
      yaw_rate_dps: { message: KINEMATIC, signal: YAW_RATE }
      lead_distance_m: { message: DSU_CRUISE, signal: LEAD_DISTANCE, unit: furlong }
  - id: sink
    type: parquet_sink
    input: decode.kinematics
    table: kinematics
