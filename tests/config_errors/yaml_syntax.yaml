drives:
  path: ../../pipelines/demo/drives
stages:
  - id: read
    type: [can_read
