"""The labels of a dashflow dataset, read from the dataset itself (`frames/_dataset.json`, which
the `parquet_sink` writes with `describe: true`), never written out here by hand:

- their names, in the order of the dataset's columns and of the models' outputs;
- which are binary (unit `bool`: a logit under binary cross-entropy, scored by accuracy) and
  which are regressions (scored by mean squared error);
- which regressions exist only while a binary label is true (lead distance and relative speed
  exist only with a lead car): found from the data, as the regressions that are never known on a
  frame where that label is false. They are trained and scored only on frames where it is true,
  as the benchmark's `score` stage scores them.

The models' outputs follow the same order; a binary label's output is its logit, named
`<label>_logit` (the benchmark pipeline's `lead_present_logit`).
"""

import dataclasses
import json
import os

import numpy as np


@dataclasses.dataclass(frozen=True)
class Labels:
    names: tuple
    units: tuple

    @classmethod
    def of_dataset(cls, out):
        path = os.path.join(out, "frames", "_dataset.json")
        try:
            with open(path) as f:
                doc = json.load(f)
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: no dataset description (the frames sink needs `describe: true`)") from None
        labels = doc.get("labels")
        if not labels or not all("name" in lab and "unit" in lab for lab in labels):
            raise ValueError(f"{path}: no `labels` list of names and units")
        return cls(tuple(lab["name"] for lab in labels), tuple(lab["unit"] for lab in labels))

    def __len__(self):
        return len(self.names)

    @property
    def binary(self):
        """Indices of the binary labels."""
        return [i for i, u in enumerate(self.units) if u == "bool"]

    @property
    def regressions(self):
        """Indices of the numeric labels."""
        return [i for i, u in enumerate(self.units) if u != "bool"]

    @property
    def outputs(self):
        """The models' output names, in the labels' order."""
        return [n + "_logit" if u == "bool" else n for n, u in zip(self.names, self.units)]

    def index(self, name):
        return self.names.index(name)

    def conditions(self, labels):
        """Per regression index, the binary label index it exists under (or None), from a
        `[frames, labels]` array of the training split (NaN where unknown)."""
        out = {}
        for k in self.regressions:
            known = ~np.isnan(labels[:, k])
            out[k] = None
            for b in self.binary:
                if known.any() and not np.any(known & (labels[:, b] == 0)) and np.any(labels[:, b] == 0):
                    out[k] = b
                    break
        return out
