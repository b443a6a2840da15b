# Decodes the real highway clip of the shared data folder (one drive per video file) into
# 256 x 256 RGB frames at 5 fps. Set DASHFLOW_DATA to another copy of the data folder,
# DASHFLOW_OUT to write elsewhere.
name: highway_video
drives:
  path: ${DASHFLOW_DATA:-../../shared/data}/video
  layout: files
  can: []
output:
  path: ${DASHFLOW_OUT:-../out/highway_video}
stages:
  - id: frames
    type: video_decode
    fps: 5
    width: 256
    height: 256
  - id: sink
    type: parquet_sink
    input: frames
    table: video_frames
    row_group_rows: 64
