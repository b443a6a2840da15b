#!/usr/bin/env python3
"""Unit checks of the training package (`dashflow_train`) on a dataset that pipelines/dataset.yaml
wrote, in the training environment: the labels read from the dataset, the augmentations' promise
that both frames of a pair move and change colour together, the batches of whole clips, the
learning-rate schedule, and the loss's masks.

    .venv-train/bin/python tests/py/check_train_units.py DATASET_OUT
"""

import sys

import numpy as np
import torch

from dashflow_train.data import Clips, clip_batches, frame_dataset, previous
from dashflow_train.labels import Labels
from dashflow_train.train import Loss, jittered, one_cycle, shifted


def main(out):
    names = Labels.of_dataset(out)
    assert names.names == ("speed_kmh", "yaw_rate_dps", "lead_present", "lead_distance_m", "lead_rel_speed_kmh"), names
    assert names.binary == [2] and names.regressions == [0, 1, 3, 4], names
    assert names.outputs[2] == "lead_present_logit", names.outputs
    train = Clips(out, "train")
    # Lead distance and relative speed exist only with a lead car: found from the data.
    assert names.conditions(train.labels) == {0: None, 1: None, 3: 2, 4: 2}, names.conditions(train.labels)

    # Pairs: each frame after the one before it in its clip, the first after itself.
    prev = previous(train)
    c = train.clips[1]
    assert prev[c["start"]] == c["start"] and prev[c["start"] + 5] == c["start"] + 4
    x, y = frame_dataset(train, 2).__getitems__([c["start"] + 5])
    assert x.shape[1] == 6 and np.array_equal(x[0, 3:].permute(1, 2, 0).numpy(), train.pixels[c["start"] + 5])
    assert np.array_equal(x[0, :3].permute(1, 2, 0).numpy(), train.pixels[c["start"] + 4])
    assert np.allclose(y.numpy(), train.labels[c["start"] + 5], equal_nan=True)

    # The augmentations treat both frames of a pair alike, and move nothing up or down.
    gen = torch.Generator().manual_seed(0)
    pair = torch.cat([x, x], dim=1)[:, :6].float()
    pair[:, 3:] = pair[:, :3]
    j = jittered(pair, 0.2, gen)
    assert torch.equal(j[:, :3], j[:, 3:]) and not torch.equal(j, pair)
    s = shifted(pair, 4, gen)
    assert torch.equal(s[:, :3], s[:, 3:])
    ramp = torch.arange(16.0).expand(1, 1, 8, 16)
    moved = shifted(ramp, 3, torch.Generator().manual_seed(1))
    assert torch.equal(moved[0, 0, 0], moved[0, 0, 7]), "rows stay where they are"

    # An epoch of whole clips: every original clip once (as one of its variants), one length
    # to a batch, only the augmentations asked for.
    rng = np.random.default_rng(0)
    batches = clip_batches(train, 2, rng, kept=[None, "flip"])
    picked = [i for b in batches for i in b]
    assert len(picked) == len(train.variants()), (len(picked), len(train.variants()))
    assert all(train.clips[i]["augmentation"] in (None, "flip") for i in picked)
    assert all(len({train.clips[i]["end"] - train.clips[i]["start"] for i in b}) == 1 for b in batches)

    # The schedule: a warm-up from 5 % to the peak, then a cosine to 0.
    f = [one_cycle(i, 100) for i in range(101)]
    assert abs(f[0] - 0.05) < 1e-9 and max(f) == 1.0 and f[100] == 0.0 and np.argmax(f) == 15

    # The loss: a regression counts only where known (and with a lead car where it needs one).
    loss = Loss(names, train.labels, np.ones(5))
    labels = torch.tensor([[50.0, 1.0, 1.0, 20.0, 0.0], [50.0, 1.0, 0.0, float("nan"), float("nan")]])
    pred = labels.nan_to_num(0.0).clone()
    pred[:, 2] = torch.tensor([20.0, -20.0])
    assert float(loss(pred, labels)) < 1e-6
    pred[1, 3] = 1000.0   # no lead car on that frame: its distance is not scored
    assert float(loss(pred, labels)) < 1e-6
    pred[0, 3] = 21.0
    assert abs(float(loss(pred, labels)) - 1.0) < 1e-5
    print("training package: labels, pairs, augmentations, batches, schedule and loss as documented")


if __name__ == "__main__":
    main(sys.argv[1])
