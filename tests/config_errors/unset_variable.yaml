drives:
  path: ${DASHFLOW_TEST_UNSET_VARIABLE}/drives
output:
  path: ${DASHFLOW_TEST_UNSET_OUT:-/tmp/dashflow-never-written}
stages:
  - id: read
    type: can_read
  - id: sink
    type: parquet_sink
    table: frames
