# Generated drives with known ground truth (`dashflow synth`, see the README): each drive's CAN
# log decoded into the kinematics table and its dashcam files into 256 x 256 frames at 5 fps.
# scripts/demo/demo.sh generates two drives with faults into out/synth first; set DASHFLOW_SYNTH to
# read other generated drives, DASHFLOW_OUT to write elsewhere. The DBC is the one `synth`
# wrote beside the drives.
name: synth_drives
drives:
  path: ${DASHFLOW_SYNTH:-../out/synth}
  can: ["can.csv", "can.log"]
output:
  path: ${DASHFLOW_OUT:-../out/synth_dataset}
stages:
  - id: read
    type: can_read
  - id: decode
    type: can_decode
    dbc: ${DASHFLOW_SYNTH:-../out/synth}/dashflow_synth.dbc
    kinematics:
      buses: [0]
      speed_kmh: { message: SPEED, signal: SPEED }
      yaw_rate_dps: { message: KINEMATICS, signal: YAW_RATE }
      lead_distance_m: { message: DSU_CRUISE, signal: LEAD_DISTANCE }
      lead_rel_speed_kmh: { message: DSU_CRUISE, signal: REL_SPEED, unit: m/s }
      lead_present: { message: DSU_CRUISE, signal: LEAD_DISTANCE, no_lead_at_least: 252 }
  - id: kinematics
    type: parquet_sink
    input: decode.kinematics
    table: kinematics
  - id: frames
    type: video_decode
    fps: 5
    width: 256
    height: 256
  - id: frames_sink
    type: parquet_sink
    input: frames
    table: video_frames
