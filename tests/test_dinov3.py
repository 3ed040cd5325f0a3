"""The DINOv3 side: the fused <-> split q/k/v conversion, loading, and batched CLS encoding."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import torch.nn.functional as F  # noqa: E402

from features.dinov3 import (  # noqa: E402
    check_resolution,
    dinov3_config,
    hf_to_hub,
    hub_to_hf,
    load_model,
    rope_periods,
)
from features.encoders import ViewEncoder  # noqa: E402
from features.views import View, ViewSet  # noqa: E402

TINY = dict(
    hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2, image_size=32
)


def tiny_model(seed=0):
    """A random DINOv3ViTModel of the ViT-S layout, shrunk, with nonzero biases everywhere."""
    config = dinov3_config("vit-s16", **TINY)
    model, info = load_model(None, random_init=True, seed=seed, config=config)
    with torch.no_grad():  # transformers zeroes biases at init; make them count in the round trip
        for name, p in model.named_parameters():
            if name.endswith("bias") or "lambda1" in name:
                p.copy_(torch.randn_like(p))
    return model, info


def assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert torch.equal(a[k], b[k]), k


def test_split_fused_split_round_trips_bit_for_bit():
    model, _ = tiny_model()
    hf = model.state_dict()
    hub = hf_to_hub(hf, model.config)
    assert "blocks.0.attn.qkv.weight" in hub and "layer.0.attention.q_proj.weight" not in hub
    assert_same(hub_to_hf(hub, model.config), hf)


def test_fused_split_fused_round_trips_bit_for_bit():
    model, _ = tiny_model()
    hub = hf_to_hub(model.state_dict(), model.config)
    assert_same(hf_to_hub(hub_to_hf(hub, model.config), model.config), hub)


def test_fused_qkv_is_meta_layout():
    """q, k, v stacked along the output dim, the key's bias masked off: Meta's LinearKMaskedBias."""
    model, _ = tiny_model()
    hub = hf_to_hub(model.state_dict(), model.config)
    attn = model.layer[1].attention
    x = torch.randn(3, 7, 32)
    w, b, mask = (hub[f"blocks.1.attn.qkv.{n}"] for n in ("weight", "bias", "bias_mask"))
    q, k, v = F.linear(x, w, b * mask).chunk(3, dim=-1)
    torch.testing.assert_close(q, attn.q_proj(x), rtol=0, atol=1e-6)
    torch.testing.assert_close(k, attn.k_proj(x), rtol=0, atol=1e-6)
    torch.testing.assert_close(v, attn.v_proj(x), rtol=0, atol=1e-6)
    # Meta's RoPE periods are the reciprocals of transformers' inverse frequencies.
    torch.testing.assert_close(1 / rope_periods(model.config), model.rope_embeddings.inv_freq)


def test_meta_checkpoint_file_loads_to_the_same_model(tmp_path):
    model, _ = tiny_model()
    hub = hf_to_hub(model.state_dict(), model.config)
    assert hub["mask_token"].shape == (1, 32)  # Meta's layout; transformers' is (1, 1, d)
    path = tmp_path / "dinov3_tiny_pretrain.pth"
    torch.save(hub, path)
    loaded, info = load_model(path, config=dinov3_config("vit-s16", **TINY))
    assert info["weights_format"] == "torch-hub" and not info["random_init"]
    assert len(info["weights_sha256"]) == 64
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(
            loaded(pixel_values=x).pooler_output, model(pixel_values=x).pooler_output
        )


def test_hugging_face_folder_loads(tmp_path):
    model, _ = tiny_model()
    model.save_pretrained(tmp_path / "hf")
    loaded, info = load_model(tmp_path / "hf")
    assert info["weights_format"] == "hf-folder" and info["view_dim"] == 32
    assert_same(loaded.state_dict(), model.state_dict())


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda sd: sd.pop("blocks.1.attn.qkv.weight"), "lacks blocks.1.attn.qkv.weight"),
        (lambda sd: sd.__setitem__("head.weight", torch.zeros(1)), "does not know: head.weight"),
        (lambda sd: sd["blocks.0.attn.qkv.bias_mask"].fill_(1), "live key bias"),
        (
            lambda sd: sd.__setitem__("rope_embed.periods", sd["rope_embed.periods"] * 2),
            "RoPE periods",
        ),
    ],
)
def test_bad_checkpoints_are_named(tmp_path, edit, message):
    model, _ = tiny_model()
    hub = hf_to_hub(model.state_dict(), model.config)
    hub["blocks.0.attn.qkv.bias"][32:64] = 1.0  # a masked key bias: harmless unless unmasked
    edit(hub)
    path = tmp_path / "bad.pth"
    torch.save(hub, path)
    with pytest.raises(ValueError, match=message) as err:
        load_model(path, config=dinov3_config("vit-s16", **TINY))
    assert str(path) in str(err.value)


def test_no_weights_is_refused_unless_random_init_is_asked_for():
    with pytest.raises(ValueError, match="no encoder weights"):
        load_model(None)
    with pytest.raises(ValueError, match="exclusive"):
        load_model(__file__, random_init=True)


def test_resolution_must_be_a_multiple_of_the_patch():
    check_resolution(512)
    with pytest.raises(ValueError, match=r"drop 6 px.*518 is DINOv2's 37 x 14.*Use 512"):
        check_resolution(518)


def test_encoder_batches_all_views_and_keeps_the_cls_token():
    model, info = tiny_model()
    views = ViewSet(
        (
            View("top", "cam_a"),
            View("wrist", "cam_b"),
            View("top_roi", "cam_a", (0.25, 0.5, 0.75, 1.0)),
        ),
        source="t",
    )
    encoder = ViewEncoder(model, info, views, resolution=32)
    assert encoder.info.compute_dtype == "float32" and encoder.info.token == "cls"
    g = torch.Generator().manual_seed(0)
    frames = {
        "cam_a": torch.randint(0, 256, (5, 48, 64, 3), dtype=torch.uint8, generator=g),
        "cam_b": torch.randint(0, 256, (5, 40, 40, 3), dtype=torch.uint8, generator=g),
    }
    out = encoder.encode(frames)
    assert out.shape == (5, 3 * 32) and out.device.type == "cpu"
    # The batched pass equals one forward per view and sample (the paper's original path).
    for j, view in enumerate(views.views):
        for b in range(5):
            pixels = encoder.preprocess(j, frames[view.camera][b : b + 1])
            with torch.no_grad():
                hidden = model(pixel_values=pixels).last_hidden_state
            torch.testing.assert_close(
                out[b, 32 * j : 32 * (j + 1)], hidden[0, 0], rtol=1e-4, atol=1e-5
            )
            assert not torch.allclose(
                out[b, 32 * j : 32 * (j + 1)], hidden[0, 1], atol=1e-3
            )  # not a register
    # The crop is the box: a change outside it leaves the ROI view alone.
    changed = {**frames, "cam_a": frames["cam_a"].clone()}
    changed["cam_a"][:, :20] = 0
    again = encoder.encode(changed)
    np.testing.assert_allclose(again[:, 64:].numpy(), out[:, 64:].numpy(), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(again[:, :32], out[:, :32])


def test_bf16_autocast_stays_close_to_float32():
    model, info = tiny_model()
    views = ViewSet((View("top", "cam_a"),), source="t")
    frames = {"cam_a": torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8)}
    full = ViewEncoder(model, info, views, 32).encode(frames)
    half = ViewEncoder(model, info, views, 32, bf16=True)
    assert half.info.compute_dtype == "bfloat16-autocast"
    cos = F.cosine_similarity(half.encode(frames), full, dim=-1)
    assert torch.all(cos > 0.99)
