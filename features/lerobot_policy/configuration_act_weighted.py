"""`act_weighted`'s configuration: lerobot's ACTConfig and one field, the sidecar's path."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.act.configuration_act import ACTConfig

POLICY_TYPE = "act_weighted"


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class ACTWeightedConfig(ACTConfig):
    """ACT (every field and default of `ACTConfig`) plus:

    sample_weights_path: a `vf weights` sidecar (`FILE.parquet`, one row per dataset frame,
        joined on the frame's global `index`); each frame's loss is multiplied by its `weight`
        and the batch mean divided by the sidecar's mean weight (docs/weights.md). None: ACT's
        own loss, with `reduction` available for `--use_rabc`.
    """

    sample_weights_path: str | None = None
