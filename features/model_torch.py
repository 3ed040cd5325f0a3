"""ValueFormer in PyTorch: the twin of `vfjax.model` for serving and for the training benchmark.

Built from the paper's own stack (`nn.TransformerEncoderLayer` with `norm_first=True`, GELU,
FFN 4 x d_model, a causal mask). Module names equal the Flax parameter paths of
`vfjax.model.ValueFormer` (`layers.0.self_attn.in_proj_weight` is Flax's
`layers_0/self_attn/in_proj/kernel`, transposed), so the exported weights load with one explicit
map. Configured from the plain dict of the model section of a run's `config.json`; never imports
jax.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


class ValueHead(nn.Module):
    def __init__(self, d_model: int, dropout: float):
        super().__init__()
        self.fc0, self.norm0 = nn.Linear(d_model, 512), nn.LayerNorm(512)
        self.fc1, self.norm1 = nn.Linear(512, 256), nn.LayerNorm(256)
        self.out = nn.Linear(256, 1)
        self.drop = nn.Dropout(dropout)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        h = self.drop(nn.functional.gelu(self.norm0(self.fc0(h))))
        h = self.drop(nn.functional.gelu(self.norm1(self.fc1(h))))
        return self.out(h)[..., 0]


class BinaryHead(nn.Module):
    def __init__(self, d_model: int):
        super().__init__()
        self.fc0, self.out = nn.Linear(d_model, 128), nn.Linear(128, 1)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.out(nn.functional.gelu(self.fc0(h)))[..., 0]


class ValueFormerTorch(nn.Module):
    def __init__(self, model_cfg: dict[str, Any]):
        super().__init__()
        c = model_cfg
        d = c["d_model"]
        time_dim = 1 if c.get("time_features", "paper") == "seconds" else 2
        self.seq_len = c["seq_len"]
        self.vision_proj = nn.Linear(c["n_views"] * c["view_dim"], d)
        self.state_proj = nn.Linear(c["state_dim"], d)
        self.time_proj = nn.Linear(time_dim, d)
        self.pos_embed = nn.Parameter(torch.zeros(c["seq_len"], d))
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                d,
                c["n_heads"],
                4 * d,
                c["dropout"],
                activation="gelu",
                batch_first=True,
                norm_first=True,
            )
            for _ in range(c["n_layers"])
        )
        self.final_norm = nn.LayerNorm(d)
        self.mc_head = ValueHead(d, c["dropout"])
        self.bin_drop = nn.Dropout(c["bin_dropout"])
        self.bin_head = BinaryHead(d)

    def forward(
        self,
        features: torch.Tensor,
        state: torch.Tensor,
        time: torch.Tensor,
        last_token_only: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(`V_mc` logit, `V_bin` logit) of the last sample of each window, `[B]` each.

        `last_token_only` runs the last layer for the last position alone, as vfjax trains (the
        same outputs, fewer FLOPs); the default is the paper's stack as it is.
        """
        S = features.shape[1]
        x = self.vision_proj(features) + self.state_proj(state) + self.time_proj(time)
        x = x + self.pos_embed[:S]
        mask = nn.Transformer.generate_square_subsequent_mask(S, device=x.device, dtype=x.dtype)
        *body, last = self.layers
        for layer in body if last_token_only else self.layers:
            x = layer(x, src_mask=mask, is_causal=True)
        if last_token_only:
            h = last.norm1(x)
            x = x[:, -1:] + last.dropout1(last.self_attn(h[:, -1:], h, h, need_weights=False)[0])
            ff = last.linear2(last.dropout(last.activation(last.linear1(last.norm2(x)))))
            x = x + last.dropout2(ff)
        h = self.final_norm(x[:, -1])
        return self.mc_head(h), self.bin_head(self.bin_drop(h))


class ValueFormerEnsemble(nn.Module):
    """Several exported members of one run; `forward` gives each member's logits, `[M, B]` each.

    Its state dict is the members' with the prefix `members.{i}.`, the layout `vf export
    --ensemble` writes.
    """

    def __init__(self, model_cfg: dict[str, Any], n_members: int):
        super().__init__()
        self.members = nn.ModuleList(ValueFormerTorch(model_cfg) for _ in range(n_members))

    def forward(
        self, features: torch.Tensor, state: torch.Tensor, time: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        outs = [m(features, state, time) for m in self.members]
        return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])


def load_exported(
    directory, device: torch.device | str = "cpu"
) -> tuple[ValueFormerEnsemble | ValueFormerTorch, dict[str, Any]]:
    """The model of a `vf export` directory, loaded with `strict=True`, in eval mode.

    Returns (module, the export's config.json). A single-member export is a `ValueFormerTorch`;
    an `--ensemble` export a `ValueFormerEnsemble`.
    """
    from pathlib import Path

    from safetensors.torch import load_file

    from vfjax.formats.export import WEIGHTS_FILE, load_export_config

    config = load_export_config(directory)
    if config["ensemble"]:
        model: nn.Module = ValueFormerEnsemble(config["model"], len(config["members"]))
    else:
        model = ValueFormerTorch(config["model"])
    state = load_file(str(Path(directory) / WEIGHTS_FILE))
    model.load_state_dict(state, strict=True)
    return model.to(device).eval().requires_grad_(False), config
