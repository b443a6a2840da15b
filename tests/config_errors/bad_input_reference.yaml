drives:
  path: ../../pipelines/demo/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    input: raed
    dbc: ../../pipelines/demo/dashflow_demo.dbc
  - id: decode2
    type: can_decode
    input: read
    dbc: ../../pipelines/demo/dashflow_demo.dbc
  - id: sink
    type: parquet_sink
    input: decode2.kinematic
    table: kinematics
  - id: decode3
    type: can_decode
    input: decode2
    dbc: ../../pipelines/demo/dashflow_demo.dbc
