drives:
  path: ./no/such/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_read
  - id: sink
    type: parquet_sink
    table: frames
