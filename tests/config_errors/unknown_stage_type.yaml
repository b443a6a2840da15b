drives:
  path: ../../pipelines/demo/drives
output:
  path: /tmp/dashflow-never-written
stages:
  - id: read
    type: can_raed
  - id: sink
    type: parquet_sink
    table: frames
