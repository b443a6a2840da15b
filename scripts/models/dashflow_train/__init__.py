"""Training the paper's models on a dataset that dashflow wrote (`pipelines/dataset.yaml`), and
exporting them to the ONNX contract of the benchmark pipeline (`pipelines/bench_trained.yaml`).

- `data`: the dataset's clips in memory (and `DashflowClips`, the PyTorch `Dataset` of
  docs/DATASET.md), labels as the dataset keeps them, never recomputed;
- `models`: the paper's CNN encoder and its four heads (per-frame baseline, GRU, LSTM,
  transformer), and the two-frame encoder variant;
- `train`: the grid of runs (batch sizes x learning rates x encoders), losses, checkpoints,
  the per-epoch loss table;
- `export`: ONNX files checked against ONNX Runtime.

`scripts/models/train.py` is the command line; docs/TRAINING.md the guide.
"""

LABELS = ["speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"]
# The heads' outputs, in the benchmark pipeline's order (lead present as a logit).
OUTPUTS = ["speed_kmh", "yaw_rate_dps", "lead_present_logit", "lead_distance_m", "lead_rel_speed_kmh"]
REGRESSIONS = [0, 1, 3, 4]
LEAD_PRESENT = 2
# What the benchmark pipeline feeds the models: RGB scaled to 0..1, ImageNet mean and std.
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]
