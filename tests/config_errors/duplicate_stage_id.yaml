drives:
  path: ../../pipelines/demo/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_read
  - id: read
    type: can_decode
    dbc: ../../pipelines/demo/dashflow_demo.dbc
  - id: sink
    type: parquet_sink
    table: can_signals
