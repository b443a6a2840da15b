# The CPU recipe (scripts/models/cpu_recipe.sh; docs/TRAINING.md): sized for the steps that two
# CPU cores give in about 11 minutes of training at 96 x 96 (12 drives of 4 minutes). Every key:
# dashflow_train.train.Config (docs/TRAINING.md, "Configuration").
encoders: [frame, pair]
heads: [baseline, gru, lstm, transformer]
architecture: plain
channels: [32, 64, 96, 128, 160]
extra: [0, 0, 0, 1, 0]
# No colour jitter, sideways shift, dropout or weight decay: together they cost skill on new
# drives (docs/TRAINING.md, "Figures").
dropout: 0.0
encoder_epochs: 5
encoder_batch: 32
encoder_lr: 0.002
weight_decay: 0.0
jitter: 0.0
shift: 0
batch_sizes: [1, 2]
learning_rates: [0.001, 0.00001]
head_epochs: 8
head_dropout: 0.0
hidden: 128
width: 128
seed: 0
parallel: true
encoder_augmentations: [flip]
