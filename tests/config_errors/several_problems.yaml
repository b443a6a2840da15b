name: several
drives:
  path: ../../pipelines/demo/drives
  globs: ["*.csv"]
outptu:
  path: /tmp/x
stages:
  - id: read
    type: can_read
    format: candmup
  - id: decode
    type: can_decode
    dbc: ../../pipelines/demo/dashflow_demo.dbc
    buses: [0, 300]
  - type: parquet_sink
    table: can_signals
  - id: kin
    type: parquet_sink
    input: decode.kinematics
    table: _hidden
