# The paper's benchmark on models trained by scripts/models/train.py (docs/TRAINING.md): the same
# stages as bench.yaml, at the resolution the models were trained at, over the paper's per-frame
# encoder with its four heads, and the two-frame variant (each head with its own copy of the
# two-frame encoder, one ONNX model from a clip's frames to its attributes):
#   .venv-train/bin/python scripts/models/train.py --dataset out/dataset --out out/train ...
#   DASHFLOW_MODELS=$PWD/out/train/runs/pair_b1_lr1e-3/onnx DASHFLOW_FRAME_MODELS=$PWD/out/train/runs/frame_b1_lr1e-3/onnx \
#     DASHFLOW_SIZE=128 dashflow run pipelines/bench_trained.yaml      # writes out/bench_trained
# The split and clip stages must be the dataset pipeline's, so that the validation split scored
# here is the one the training never saw.
name: bench_trained
drives:
  path: ${DASHFLOW_SYNTH:-../out/synth}
  can: ["can.csv", "can.log"]
output:
  path: ${DASHFLOW_OUT:-../out/bench_trained}
stages:
  # CAN logs -> the sparse kinematics table (a row per CAN frame that carries a label).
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
  # Dashcam files -> 256 x 256 RGB frames at 5 fps (the paper's input).
  - id: frames
    type: video_decode
    fps: 5
    width: ${DASHFLOW_SIZE:-256}
    height: ${DASHFLOW_SIZE:-256}
  # Each frame on the CAN clock (time minus the camera's offset, here from each drive's
  # synth.json; a real fleet writes `camera_offset_ns` into drive.json, sets camera_offset_s,
  # or has it estimated from the data with `offset: auto`, see the README), with the five
  # labels at that instant; a coverage and an alignment row per drive.
  - id: align
    type: align
    inputs: { frames: frames, kinematics: decode.kinematics }
    offset_file: synth.json
    gap_periods: 5               # no label across more than 5 of its message periods
    rel_speed_class_kmh: 2.0     # closing / steady / opening
  - id: split
    type: split
    input: align.frames
    fractions: { train: 0.86, validation: 0.14 }
  - id: clip
    type: clip
    input: split
    seconds: 40
  # To score only the validation clips (as the paper's tables do), put a filter here and feed
  # `cnn` from it:
  #   - id: validation
  #     type: filter
  #     input: clip.frames
  #     column: split
  #     values: [validation]
  # The two-frame variant: each model sees a whole clip's frames, [1, 200, 3, H, W].
  - id: pair_baseline
    type: infer
    input: clip.frames
    model: ${DASHFLOW_MODELS:-../out/train/runs/pair_b1_lr1e-3/onnx}/pair_baseline.onnx
    feed: &clips { name: clips, from: pixels, layout: BTCHW, color: rgb, scale: 0.00392156862745098, mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225] }
    outputs:
      attributes: { prefix: pair_baseline_, columns: &attributes [speed_kmh, yaw_rate_dps, lead_present_logit, lead_distance_m, lead_rel_speed_kmh] }
  - id: pair_gru
    type: infer
    input: pair_baseline
    model: ${DASHFLOW_MODELS:-../out/train/runs/pair_b1_lr1e-3/onnx}/pair_gru.onnx
    feed: *clips
    outputs:
      attributes: { prefix: pair_gru_, columns: *attributes }
  - id: pair_lstm
    type: infer
    input: pair_gru
    model: ${DASHFLOW_MODELS:-../out/train/runs/pair_b1_lr1e-3/onnx}/pair_lstm.onnx
    feed: *clips
    outputs:
      attributes: { prefix: pair_lstm_, columns: *attributes }
  - id: pair_transformer
    type: infer
    input: pair_lstm
    model: ${DASHFLOW_MODELS:-../out/train/runs/pair_b1_lr1e-3/onnx}/pair_transformer.onnx
    feed: *clips
    outputs:
      attributes: { prefix: pair_transformer_, columns: *attributes }
  # Each frame to 512 latents: the paper's CNN (channels [3, 32, 64, 64, 128, 256], blocks
  # [1, 1, 2, 2, 4, 4]), fed as the contract it was trained with says: NCHW, RGB, scaled to
  # 0..1 and normalised with the ImageNet mean and std.
  - id: cnn
    type: infer
    input: pair_transformer
    model: ${DASHFLOW_FRAME_MODELS:-../out/train/runs/frame_b1_lr1e-3/onnx}/encoder.onnx
    batch: 16
    feed:
      name: image
      from: pixels
      layout: NCHW
      color: rgb
      scale: 0.00392156862745098
      mean: [0.485, 0.456, 0.406]
      std: [0.229, 0.224, 0.225]
    outputs:
      latent: { column: latent }
    drop: [pixels]
  # The heads see a whole clip's latents, [1, 200, 512], and give the five attributes per frame.
  - id: baseline
    type: infer
    input: cnn
    model: ${DASHFLOW_FRAME_MODELS:-../out/train/runs/frame_b1_lr1e-3/onnx}/head_baseline.onnx
    feed: { name: latents, from: latent, layout: BTC }
    outputs:
      attributes: { prefix: baseline_, columns: *attributes }
  - id: gru
    type: infer
    input: baseline
    model: ${DASHFLOW_FRAME_MODELS:-../out/train/runs/frame_b1_lr1e-3/onnx}/head_gru.onnx
    feed: { name: latents, from: latent, layout: BTC }
    outputs:
      attributes: { prefix: gru_, columns: *attributes }
  - id: lstm
    type: infer
    input: gru
    model: ${DASHFLOW_FRAME_MODELS:-../out/train/runs/frame_b1_lr1e-3/onnx}/head_lstm.onnx
    feed: { name: latents, from: latent, layout: BTC }
    outputs:
      attributes: { prefix: lstm_, columns: *attributes }
  - id: transformer
    type: infer
    input: lstm
    model: ${DASHFLOW_FRAME_MODELS:-../out/train/runs/frame_b1_lr1e-3/onnx}/head_transformer.onnx
    feed: { name: latents, from: latent, layout: BTC }
    outputs:
      attributes: { prefix: transformer_, columns: *attributes }
    drop: [latent]
  - id: score
    type: score
    input: transformer
    models: [baseline, gru, lstm, transformer, pair_baseline, pair_gru, pair_lstm, pair_transformer]
    rel_speed_class_kmh: 2.0     # as align's
  - id: truth
    type: select
    input: transformer
    columns: [split, clip_id, clip_frame, can_time, speed_kmh, yaw_rate_dps, lead_present, lead_distance_m, lead_rel_speed_kmh, lead_rel_speed_class]
  # Driving events by the default rule set of events.yaml: from each model's predictions, and
  # from the CAN labels of the same frames; each model's events scored against the labels'
  # (event_matches/_report.md after the run). Events are found only on the clips' frames, so
  # the labels' events outside a model's clips are not scored against it.
  - id: truth_events
    type: events
    input: truth
    rules_from: events.yaml
    source: ground_truth
  - id: model_events
    type: events
    input: score.predictions
    group_by: model              # one event stream per model, its name in `source`
    rules_from: events.yaml
  - id: event_eval
    type: event_eval
    inputs: { found: model_events, reference: truth_events, observed: model_events.observed }
    tolerance_s: 0.5
  - id: model_events_sink
    type: parquet_sink
    input: model_events
    table: model_events
  - id: truth_events_sink
    type: parquet_sink
    input: truth_events
    table: truth_events
  - id: event_matches_sink
    type: parquet_sink
    input: event_eval
    table: event_matches
  - id: predictions_sink
    type: parquet_sink
    input: score.predictions
    table: predictions
    partition_by: split
  - id: metrics_sink
    type: parquet_sink
    input: score.metrics
    table: metrics
  - id: truth_sink
    type: parquet_sink
    input: truth
    table: truth
    partition_by: split
