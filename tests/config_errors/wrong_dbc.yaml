drives:
  path: ../../pipelines/demo/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    dbc: ../../pipelines/demo/drives/drive_c/notes.csv
  - id: sink
    type: parquet_sink
    table: can_signals
