"""Training the paper's models on a dataset that dashflow wrote (`pipelines/dataset.yaml`), and
exporting them to the ONNX contract of the benchmark pipeline (`pipelines/bench_trained.yaml`).

- `labels`: the dataset's labels, their kinds and masks, read from the dataset;
- `data`: the dataset's clips in memory (and `DashflowClips`, the PyTorch `Dataset` of
  docs/DATASET.md), labels as the dataset keeps them, never recomputed; the `Dataset` of frames
  shuffled across the split that the encoders train on; batches of whole clips;
- `models`: the CPU recipe's plain CNN encoder, the paper's CNN, their four heads (per-frame
  baseline, GRU, LSTM, transformer), the pair encoder variant;
- `train`: the recipe: encoders on shuffled frames, latents once, the heads' grid (batch sizes x
  learning rates) on whole clips of latents; losses, checkpoints, the per-epoch loss table;
- `export`: ONNX files checked against ONNX Runtime.

`scripts/models/train.py` is the command line; docs/TRAINING.md the guide.
"""

# What the benchmark pipeline feeds the models: RGB scaled to 0..1, ImageNet mean and std.
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]
