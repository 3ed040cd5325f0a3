"""A `vf weights` sidecar in a torch / LeRobot training loop (docs/weights.md).

    from features.lerobot_weights import SidecarWeights

    side = SidecarWeights("weights.parquet")
    # (a) a weighted loss, the paper's way: each frame's loss times its weight
    loss = side.weighted_mean(per_sample_loss, batch["index"])
    # (b) a weighted sampler: frames drawn in proportion to their weight, plain loss
    loader = DataLoader(dataset, batch_size=64, sampler=side.sampler(dataset))

The sidecar is joined on LeRobot's global frame `index`, which every `LeRobotDataset` item
carries. Inside `lerobot-train`, where the loader is lerobot's, the `act_weighted` policy of
`features.lerobot_policy` applies (a) through its `sample_weights_path`. Every lookup checks
that the frames asked for are the sidecar's: a batch from another dataset is an error naming
the sidecar and the frame, never a silent NaN or a weight of another frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import Tensor
from torch.utils.data import WeightedRandomSampler

from vfjax.formats.errors import VfError
from vfjax.formats.predictions import read_sidecar_summary


class SidecarError(VfError):
    """A sidecar that does not fit the frames it is asked to weight."""


class SidecarWeights:
    """The per-frame weights of a `vf weights` sidecar, looked up by global frame index.

    `mean` is the mean weight over the sidecar's frames: dividing the weighted batch mean by it
    (a constant) keeps the loss on the unweighted loss's scale, so the learning rate need not
    change (docs/weights.md, "Using the sidecar in a LeRobot training loop")."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise SidecarError(f"{self.path}: no such weights sidecar (write it with vf weights)")
        self.summary = read_sidecar_summary(self.path)  # refuses a parquet vf weights did not write
        table = pq.read_table(self.path, columns=["index", "weight"])
        index = table["index"].to_numpy().astype(np.int64)
        weight = table["weight"].to_numpy().astype(np.float32)
        if len(index) == 0:
            raise SidecarError(f"{self.path}: the sidecar has no frames")
        if index.min() < 0 or len(np.unique(index)) != len(index):
            raise SidecarError(f"{self.path}: its index column repeats or is negative")
        if not np.all(np.isfinite(weight)) or weight.min() < 0:
            raise SidecarError(f"{self.path}: weights must be finite and non-negative")
        by_index = np.full(int(index.max()) + 1, np.nan, np.float32)
        by_index[index] = weight
        self.index = index
        self.weight = weight
        self.by_index = torch.from_numpy(by_index)
        self.mean = float(weight.mean())
        if self.mean <= 0:
            raise SidecarError(f"{self.path}: every weight is 0: nothing to train on")

    def of(self, index: Tensor | np.ndarray) -> Tensor:
        """The weights of the frames with these global indices (a tensor on the CPU)."""
        idx = torch.as_tensor(index).to("cpu", torch.int64).reshape(-1)
        outside = (idx < 0) | (idx >= len(self.by_index))
        w = torch.full(idx.shape, float("nan"))
        w[~outside] = self.by_index[idx[~outside]]
        missing = torch.isnan(w)
        if missing.any():
            frame = int(idx[missing][0])
            raise SidecarError(
                f"{self.path}: frame index {frame} is not in the sidecar "
                f"({int(missing.sum())} of {len(idx)} frames asked for): it was written for "
                "another dataset"
            )
        return w

    def weighted_mean(self, per_sample: Tensor, index: Tensor) -> Tensor:
        """`mean(w_i l_i) / mean_w`: the batch's sidecar-weighted loss, on the unweighted scale."""
        w = self.of(index).to(per_sample.device, per_sample.dtype)
        return (per_sample * w).mean() / self.mean

    def sampler(self, dataset, num_samples: int | None = None, generator=None):
        """A `WeightedRandomSampler` over `dataset`'s positions (a `LeRobotDataset`, or anything
        with `hf_dataset["index"]`), each drawn with probability proportional to its frame's
        weight, with replacement; `num_samples` defaults to the dataset's length."""
        positions = np.asarray(dataset.hf_dataset["index"])
        per_item = self.of(positions).double()
        if float(per_item.sum()) <= 0:
            raise SidecarError(f"{self.path}: every frame of the dataset has weight 0")
        n = len(positions) if num_samples is None else num_samples
        return WeightedRandomSampler(per_item, num_samples=n, replacement=True, generator=generator)
