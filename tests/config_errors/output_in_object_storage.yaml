# The run's own files need a local folder; the tables go to object storage as Delta tables.
name: output_in_object_storage
drives:
  path: ../../pipelines/demo/drives
output:
  path: s3://datasets/demo
  tables: s3://datasets/demo
stages:
  - id: read
    type: can_read
  - id: sink
    type: parquet_sink
    table: frames
