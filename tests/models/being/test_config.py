"""Presets (Table 2 / 3 sizes), the paper preset's parameter count, validation."""

import pytest
import torch

from wamlab.models.being.config import BeingConfig, uniform_layers
from wamlab.policy import make_policy


def test_uniform_layers_reproduce_table_2():
    assert uniform_layers(30, 6) == (1, 7, 13, 18, 24, 30)
    assert uniform_layers(4, 2) == (1, 4)
    assert uniform_layers(5, 1) == (5,)
    assert BeingConfig.from_preset("cpu").layers_connected == (1, 4)


def _expected_params(c: BeingConfig) -> dict[str, int]:
    """Parameter count written out from the architecture (Table 2 widths), independently of the code."""
    d, e, Dz, P, S, A, H = c.prior_dim, c.expert_dim, c.latent_dim, c.tokens_per_frame, c.state_dim, c.action_dim, c.chunk_size
    per_layer = 0
    for r in (c.video_ffn_ratio, c.motion_ffn_ratio):
        h = int(d * r)
        per_layer += 3 * d * d + d * d + d  # shared attention: this modality's q, k, v (no bias), out
        per_layer += 3 * d * d + d * d + d  # its cross-attention to the instruction
        per_layer += d * h + h + h * d + d  # its FFN
        per_layer += d * 9 * d + 9 * d  # its adaLN (attention, cross-attention, FFN: 3 x shift/scale/gate)
    prior = c.prior_layers * per_layer
    prior += (Dz * d + d) + (22 * d + d) + P * d + 2 * d  # input projections, slot and type embeddings
    prior += 256 * d + d + d * d + d  # flow-time embedder
    prior += 2 * 384 + 384 * d + d  # instruction features -> width
    prior += 2 * (d * 2 * d + 2 * d) + (d * Dz + Dz) + (d * 22 + 22)  # output adaLN + heads
    blk = (e * 3 * e + 3 * e) + (e * e + e) + 2 * d + 2 * (d * e + e) + 2 * (e * e + e)
    blk += int(e * c.expert_ffn_ratio) * (2 * e + 1) + e + (e * 6 * e + 6 * e)
    expert = c.expert_layers * blk
    expert += (A * e + e) + H * e + (256 * e + e + e * e + e) + (Dz * e + e) + c.query_tokens * e + (S * e + e) + 2 * e
    expert += (44 * e + e) + 4 * e + (e * 2 * e + 2 * e) + (e * A + A)
    return {"prior": prior, "expert": expert}


def test_paper_preset_has_table_2_sizes_and_its_parameter_count():
    c = BeingConfig.from_preset("paper")
    assert (c.prior_layers, c.prior_dim, c.prior_heads) == (30, 768, 24)
    assert (c.video_ffn_ratio, c.motion_ffn_ratio) == (6.0, 2.0)
    assert (c.expert_layers, c.expert_dim, c.expert_heads, c.expert_ffn_ratio) == (6, 384, 8, 4.0)
    assert c.layers_connected == (1, 7, 13, 18, 24, 30)
    assert (c.window, c.context, c.num_inference_steps, c.chunk_size) == (25, 5, 10, 20)
    assert c.refresh_every * 1 / 50 == 3.5 and c.n_action_steps / 50 == 0.4  # 50 Hz commands
    from wamlab.models.being.model import BeingPolicy

    with torch.device("meta"):  # ~1B parameters: count them without allocating
        pol = BeingPolicy(c)
    n_prior = sum(p.numel() for p in pol.prior.parameters())
    n_expert = sum(p.numel() for p in pol.expert.parameters())
    want = _expected_params(c)
    assert n_prior == want["prior"] and n_expert == want["expert"]
    # 0.89B prior (adaLN-Zero: 9 vectors per modality and layer) + 22.0M expert
    assert (n_prior, n_expert) == (889_560_214, 22_037_008)
    ffn = pol.prior.blocks[0].ffn
    assert (ffn["video"].hidden_dim, ffn["motion"].hidden_dim) == (4608, 1536)


def test_cpu_preset_count_matches_the_formula():
    c = BeingConfig.from_preset("cpu")
    assert (c.tokens_per_frame, c.query_tokens) == (5, 65)  # prior frames pooled 2 x 2, the expert's 8 x 8
    torch.manual_seed(0)
    pol = make_policy("being", c, device="cpu")
    want = _expected_params(c)
    assert sum(p.numel() for p in pol.prior.parameters()) == want["prior"]
    assert sum(p.numel() for p in pol.expert.parameters()) == want["expert"]


@pytest.mark.parametrize("field,value,match", [
    ("stage", "finetune", "BeingConfig.stage"),
    ("prior_dim", 30, "BeingConfig.prior_dim"),
    ("connected_layers", (1, 9), "BeingConfig.connected_layers"),
    ("connected_layers", (1,), "BeingConfig.connected_layers"),
    ("refresh_every", 4, "BeingConfig.refresh_every"),
    ("refresh_every", 100, "BeingConfig.refresh_every"),
    ("cameras", ("wrist_left",), "BeingConfig.cameras"),
    ("motion_dim", 23, "BeingConfig.motion_dim"),
    ("lambda_traj", -1.0, "BeingConfig.lambda_traj"),
])
def test_validation_names_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        BeingConfig.from_preset("cpu", **{field: value})


def test_config_round_trips_through_json():
    c = BeingConfig.from_preset("paper")
    assert BeingConfig.from_dict(c.to_dict()) == c
