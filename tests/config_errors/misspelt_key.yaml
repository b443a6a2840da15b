drives:
  path: ../../pipelines/demo/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_read
    batch_row: 1000
  - id: decode
    type: can_decode
    dbc: ../../pipelines/demo/dashflow_demo.dbc
  - id: sink
    type: parquet_sink
    tabel: can_signals
