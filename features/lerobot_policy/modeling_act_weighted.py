"""`act_weighted`: lerobot's ACTPolicy whose `forward` takes `reduction` and sidecar weights.

The per-sample loss is ACT's own loss taken apart by sample: the L1 term's mean over the chunk
and the action dimensions (padded steps count as zeros, as in ACT's `.mean()`) plus `kl_weight`
times the sample's KL divergence, so its batch mean is exactly `ACTPolicy.forward`'s loss
(tests/test_lerobot_train.py checks it).
"""

from __future__ import annotations

import torch.nn.functional as F
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.utils.constants import ACTION, OBS_IMAGES
from torch import Tensor

from features.lerobot_policy.configuration_act_weighted import POLICY_TYPE, ACTWeightedConfig
from features.lerobot_weights import SidecarWeights


class ACTWeightedPolicy(ACTPolicy):
    config_class = ACTWeightedConfig
    name = POLICY_TYPE

    def __init__(self, config: ACTWeightedConfig, **kwargs):
        super().__init__(config, **kwargs)
        self._sidecar: tuple[str, SidecarWeights] | None = None  # read at the first weighted step

    @property
    def sidecar(self) -> SidecarWeights | None:
        """The config's sidecar, read when a loss first needs it (a checkpoint whose sidecar has
        since moved still loads and predicts)."""
        path = self.config.sample_weights_path
        if not path:
            return None
        if self._sidecar is None or self._sidecar[0] != path:
            self._sidecar = (path, SidecarWeights(path))
        return self._sidecar[1]

    def per_sample_loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """ACT's loss for each sample of the batch, shape [B], and its logging dict."""
        if self.config.image_features:
            batch = dict(batch)  # shallow copy so that adding a key doesn't modify the original
            batch[OBS_IMAGES] = [batch[key] for key in self.config.image_features]
        actions_hat, (mu_hat, log_sigma_x2_hat) = self.model(batch)
        l1 = F.l1_loss(batch[ACTION], actions_hat, reduction="none")
        l1 = (l1 * ~batch["action_is_pad"].unsqueeze(-1)).flatten(1).mean(-1)
        loss_dict = {"l1_loss": l1.mean().item()}
        loss = l1
        if self.config.use_vae:
            kld = (-0.5 * (1 + log_sigma_x2_hat - mu_hat.pow(2) - log_sigma_x2_hat.exp())).sum(-1)
            loss_dict["kld_loss"] = kld.mean().item()
            loss = l1 + kld * self.config.kl_weight
        return loss, loss_dict

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """ACT's training loss: `reduction="mean"` a scalar (sidecar-weighted when the config
        names one), `"none"` one loss per sample for the caller to weight (RA-BC)."""
        loss, loss_dict = self.per_sample_loss(batch)
        sidecar = self.sidecar
        if reduction == "none":
            if sidecar is not None:
                raise ValueError(
                    f"act_weighted: sample_weights_path ({sidecar.path}) and a caller's "
                    "per-sample weights (lerobot-train --use_rabc) would both weight the loss; "
                    "use one"
                )
            return loss, loss_dict
        if reduction != "mean":
            raise ValueError(f"act_weighted: reduction must be 'mean' or 'none', not {reduction!r}")
        if sidecar is None:
            return loss.mean(), loss_dict
        loss_dict["sidecar_mean_weight"] = sidecar.of(batch["index"]).mean().item()
        return sidecar.weighted_mean(loss, batch["index"]), loss_dict
