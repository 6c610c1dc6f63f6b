"""PointNet, GP2E and the head: shapes for any N, the spec's layer semantics, and a working attention."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from common.config import ConfigError, from_dict
from common.policy import GP2E, GP2EConfig, PointNet, PolicyConfig, TanhMeanHead, build_policy, gp2e
from common.policy.gp2e import (
    AttentionMaxOverPoints,
    FourierRelativeBias,
    KeysAndMaxOverPoints,
    attention_output,
)
from common.policy.pointnet import max_and_index_over_points, max_over_points, point_features

STATE_DIM = 7
ACTION_LOW = np.array([-1.0, -1.0, -0.01], dtype=np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 0.04], dtype=np.float32)


pytestmark = pytest.mark.usefixtures("single_thread")


def make_batch(batch: int, points: int, seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return {
        "xyz": torch.randn(batch, points, 3, generator=generator) * 0.3,
        "rgb": torch.rand(batch, points, 3, generator=generator),
        "state": torch.randn(batch, STATE_DIM, generator=generator),
    }


def gp2e_config(**overrides) -> PolicyConfig:
    return PolicyConfig(backbone="gp2e", gp2e=GP2EConfig(**overrides))


def reference_attention(model: GP2E, c: torch.Tensor, p4: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Eq. 4 written out with an explicit N x N softmax."""
    q, k, v = model._heads(model.query(c)), model._heads(model.key(p4)), model._heads(model.value(c))
    logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]) + bias
    return (logits.softmax(dim=-1) @ v).transpose(1, 2).flatten(2)


@pytest.mark.parametrize("backbone", ["pointnet", "gp2e"])
@pytest.mark.parametrize("points", [1, 37, 1200, 2400])
def test_action_shape_for_any_point_count(backbone, points):
    policy = build_policy(PolicyConfig(backbone=backbone), STATE_DIM, ACTION_LOW, ACTION_HIGH)
    action = policy(make_batch(2, points))
    assert action.shape == (2, 3)
    assert torch.isfinite(action).all()


def test_pointnet_is_the_maniskill2_learn_baseline():
    """Bias-free pointwise layers 6-64-128-512, LayerNorm(eps 1e-6) + ReLU on every layer, max over points,
    checked against the same function written with kernel-1 Conv1d on (B, C, N)."""
    model = PointNet()
    batch = make_batch(3, 50)
    x = torch.cat([batch["xyz"], batch["rgb"]], dim=-1).transpose(1, 2)  # (B, 6, N)
    for block, width in zip(model.layers, [64, 128, 512], strict=True):
        linear, norm = block[0], block[1]
        assert linear.bias is None and linear.out_features == width and norm.eps == 1e-6
        x = F.conv1d(x, linear.weight.unsqueeze(-1))
        x = F.relu(F.layer_norm(x.transpose(1, 2), (width,), norm.weight, norm.bias, 1e-6)).transpose(1, 2)
    expected = x.amax(dim=2)
    torch.testing.assert_close(model(batch["xyz"], batch["rgb"]), expected)
    assert model.feature_dim == 512


def test_input_features_take_rgb_as_given():
    """Observation processing already divides by 255 (and goal points carry -1): no second scaling."""
    xyz = torch.randn(1, 4, 3)
    rgb = torch.tensor([[[0.5, 1.0, 0.0], [-1.0, -1.0, -1.0], [0.2, 0.3, 0.4], [1.0, 1.0, 1.0]]])
    torch.testing.assert_close(point_features(xyz, rgb), torch.cat([xyz, rgb], dim=-1))


@pytest.mark.parametrize(("fusion", "channels"), [("p1_p2_p3", 198), ("p2_p3_p4", 704)])
def test_gp2e_fusion_width(fusion, channels):
    model = GP2E(GP2EConfig(fusion=fusion))
    assert model.query.in_features == channels and model.value.in_features == channels
    assert model.key.in_features == 512
    batch = make_batch(2, 20)
    assert model(batch["xyz"], batch["rgb"]).shape == (2, model.config.value_dim + 512)


@pytest.mark.parametrize(
    "config",
    [
        GP2EConfig(num_heads=2, key_dim=8, value_dim=6, fourier_frequencies=5),  # v padded to q/k width
        GP2EConfig(num_heads=1, key_dim=8, value_dim=64, fourier_frequencies=4),  # q/k padded to v width
        GP2EConfig(fusion="p2_p3_p4", num_heads=2, key_dim=16, value_dim=16, fourier_frequencies=8),
    ],
)
def test_fourier_bias_attention_equals_explicit_eq4(config):
    """The folded bias gives exactly softmax(QK^T / sqrt(d_k) + B) V, B a Fourier series of the offsets."""
    torch.manual_seed(0)
    model = GP2E(config)
    bias_module = model.position_bias
    assert isinstance(bias_module, FourierRelativeBias)
    xyz = torch.randn(2, 23, 3) * 0.3
    c = torch.randn(2, 23, model.query.in_features)
    p4 = torch.randn(2, 23, 512)

    offsets = xyz[:, :, None, :] - xyz[:, None, :, :]
    phase = offsets @ bias_module.frequencies.t()
    closed_form = torch.einsum("bijm,hm->bhij", phase.cos(), bias_module.cos_amplitude) + torch.einsum(
        "bijm,hm->bhij", phase.sin(), bias_module.sin_amplitude
    )
    torch.testing.assert_close(bias_module.dense(xyz), closed_form, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        bias_module.dense(xyz + torch.tensor([0.7, -0.2, 1.5])), closed_form, atol=1e-4, rtol=1e-4
    )
    torch.testing.assert_close(
        model.attention(c, p4, xyz), reference_attention(model, c, p4, closed_form), atol=1e-5, rtol=1e-4
    )


def test_the_keys_and_max_node_has_the_gradients_of_the_two_operations():
    p4 = torch.randn(3, 11, 7, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(4, 7, dtype=torch.float64, requires_grad=True)
    keys, peak = KeysAndMaxOverPoints.apply(p4, weight)
    torch.testing.assert_close(keys, p4 @ weight.t())
    torch.testing.assert_close(peak, p4.amax(dim=1))
    assert torch.autograd.gradcheck(KeysAndMaxOverPoints.apply, (p4, weight))


@pytest.mark.parametrize("options", [
    {"fusion": "p1_p2_p3"},
    {"fusion": "p2_p3_p4"},
    {"num_heads": 2, "key_dim": 16, "value_dim": 16, "position_bias": "none"},
])
def test_gp2e_forward_equals_its_per_point_features_pooled(options):
    """forward (one node for the keys and P4's max, one for the attention and G's max) computes Eq. 3
    on encode_points' G and P4, with the same gradients for every weight, each a tensor of its own."""
    torch.manual_seed(0)
    model = GP2E(GP2EConfig(**options))
    batch = make_batch(2, 40)
    def pooled_per_point_features() -> torch.Tensor:
        g, p4 = model.encode_points(batch["xyz"], batch["rgb"])
        return torch.cat([max_over_points(g), max_over_points(p4)], dim=-1)

    gradients = []
    for compute in (lambda: model(batch["xyz"], batch["rgb"]), pooled_per_point_features):
        model.zero_grad()
        output = compute()
        output.pow(2).sum().backward()
        gradients.append((output.detach(), [p.grad.clone() for p in model.parameters()]))
    (fused, fused_grads), (plain, plain_grads) = gradients
    storages = [grad.untyped_storage().data_ptr() for grad in fused_grads]
    assert len(set(storages)) == len(storages), "each weight's gradient must be a tensor of its own (DDP)"
    torch.testing.assert_close(fused, plain)
    for a, b in zip(fused_grads, plain_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)  # fp32: two summation orders


def count_kernel_calls(monkeypatch) -> list[int]:
    """Counts calls of the fused attention kernel from here on."""
    calls = []
    kernel = F.scaled_dot_product_attention

    def counted_kernel(*args, **kwargs):
        calls.append(1)
        return kernel(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", counted_kernel)
    return calls


@pytest.mark.parametrize("samples_per_block", [1, 4])
def test_blocked_attention_is_attention_across_blocks(samples_per_block, monkeypatch):
    """In float64 the blocked attention is softmax(q k^T * scale) v, also when the B x H rows split into
    several blocks and the last one is short."""
    points = 6
    monkeypatch.setattr(gp2e, "BF16_ATTENTION_BLOCK_BYTES", samples_per_block * points * points * 8)
    generator = torch.Generator().manual_seed(0)
    q, k = (torch.randn(3, 2, points, 5, dtype=torch.float64, generator=generator) for _ in range(2))
    v = torch.randn(3, 2, points, 4, dtype=torch.float64, generator=generator)
    assert gp2e.samples_per_block(q) == samples_per_block
    torch.testing.assert_close(gp2e.blocked_attention(q, k, v, 0.7),
                               torch.softmax(q @ k.transpose(-1, -2) * 0.7, dim=-1) @ v)


def test_bf16_attention_outside_autograd_is_blocked_where_the_logits_are_bounded(monkeypatch):
    """The blocked path runs in bf16 on a CPU without autograd; with autograd, or logits past the limit
    for exp without the max subtraction, the fused kernel runs, and all agree with fp32."""
    generator = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 1, 50, 16, generator=generator).bfloat16() for _ in range(3))
    expected = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), scale=0.25)
    kernel_calls = count_kernel_calls(monkeypatch)
    with torch.no_grad():
        blocked = attention_output(q, k, v, 0.25)
    assert not kernel_calls
    monkeypatch.setattr(gp2e, "UNSHIFTED_EXP_MAX_LOGIT", 0.0)
    with torch.no_grad():
        past_the_limit = attention_output(q, k, v, 0.25)
    assert len(kernel_calls) == 1
    monkeypatch.undo()
    kernel_calls = count_kernel_calls(monkeypatch)
    with_autograd = attention_output(q.requires_grad_(), k, v, 0.25)
    assert len(kernel_calls) == 1
    for output in (blocked, past_the_limit, with_autograd):
        assert output.dtype == torch.bfloat16
        torch.testing.assert_close(output.float(), expected, atol=2e-2, rtol=2e-2)


@pytest.mark.parametrize(("heads", "value_width"), [(1, 4), (2, 3)])
def test_attention_max_node_has_the_gradients_of_attention_then_max(heads, value_width):
    """In float64 the one node is max over points of softmax(q k^T * scale) v, with exact gradients,
    though its backward pass recomputes only the rows that hold a channel's max."""
    generator = torch.Generator().manual_seed(0)
    q, k = (torch.randn(3, heads, 7, 5, dtype=torch.float64, generator=generator) for _ in range(2))
    v = torch.randn(3, heads, 7, value_width, dtype=torch.float64, generator=generator)
    expected = (torch.softmax(q @ k.transpose(-1, -2) * 0.7, dim=-1) @ v).amax(dim=2)
    torch.testing.assert_close(AttentionMaxOverPoints.apply(q, k, v, 0.7), expected)
    leaves = [x.requires_grad_() for x in (q, k, v)]
    assert torch.autograd.gradcheck(lambda *x: AttentionMaxOverPoints.apply(*x, 0.7), leaves)


@pytest.mark.parametrize(("points", "magnitude"), [(40, 1.0), (300, 1.0), (300, 6.0)])
def test_bf16_attention_max_on_cpu_matches_float32(points, magnitude, monkeypatch):
    """In bf16 on a CPU the node's forward runs blocked (the fused kernel where logits are too large for
    exp without the max subtraction, here up to about 150), and its output and gradients agree with
    fp32 on the same rounded inputs: the output to bf16 precision, the gradients, taken at the points
    bf16 found the maxima at (rounding may move a max to another point), to 1 %."""
    generator = torch.Generator().manual_seed(0)
    q, k = (torch.randn(2, 2, points, 16, generator=generator).mul(magnitude).bfloat16() for _ in range(2))
    v = torch.randn(2, 2, points, 16, generator=generator).bfloat16()
    kernel_calls = count_kernel_calls(monkeypatch)
    leaves = [x.requires_grad_() for x in (q, k, v)]
    output = AttentionMaxOverPoints.apply(*leaves, 0.25)
    assert output.dtype == torch.bfloat16
    assert bool(kernel_calls) == (magnitude > 1.0)
    output.float().sum().backward()
    with torch.no_grad():
        _, index = max_and_index_over_points(attention_output(q, k, v, 0.25).flatten(0, 1))
    expected_leaves = [x.detach().float().requires_grad_() for x in (q, k, v)]
    attended = F.scaled_dot_product_attention(*expected_leaves, scale=0.25)
    torch.testing.assert_close(output.float(), attended.amax(dim=2), atol=2e-2, rtol=2e-2)
    attended.gather(2, index.unflatten(0, (2, 2)).unsqueeze(2)).sum().backward()
    for leaf, expected_leaf in zip(leaves, expected_leaves, strict=True):
        error = (leaf.grad.float() - expected_leaf.grad).norm() / expected_leaf.grad.norm()
        assert error < 0.01, error


def test_mlp_bias_attention_equals_explicit_eq4_across_chunks():
    torch.manual_seed(0)
    model = GP2E(GP2EConfig(position_bias="mlp", num_heads=2, key_dim=8, value_dim=8, query_chunk=5))
    xyz = torch.randn(2, 23, 3) * 0.3
    c = torch.randn(2, 23, 198, requires_grad=True)
    p4 = torch.randn(2, 23, 512)
    offsets = xyz[:, :, None, :] - xyz[:, None, :, :]
    bias = model.position_bias.second(F.relu(model.position_bias.first(offsets))).permute(0, 3, 1, 2)
    output = model.attention(c, p4, xyz)
    torch.testing.assert_close(output, reference_attention(model, c, p4, bias), atol=1e-5, rtol=1e-4)
    output.sum().backward()  # through the checkpointed chunks
    assert model.position_bias.first.weight.grad.abs().sum() > 0


@pytest.mark.parametrize("position_bias", ["fourier", "mlp", "none"])
def test_gp2e_attention_is_not_degenerate(position_bias):
    """Gradients reach the query and key projections (a softmax over one element would give none), and
    moving one far-away point changes the attended feature G of every other point, which P4 cannot."""
    torch.manual_seed(0)
    policy = build_policy(gp2e_config(position_bias=position_bias), STATE_DIM, ACTION_LOW, ACTION_HIGH)
    model = policy.backbone
    batch = make_batch(2, 64)
    model(batch["xyz"], batch["rgb"]).pow(2).sum().backward()
    for projection in (model.query, model.key, model.value):
        assert projection.weight.grad.abs().sum() > 0
    if position_bias != "none":
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.position_bias.parameters())

    with torch.no_grad():
        g_before, p4_before = model.encode_points(batch["xyz"], batch["rgb"])
        moved_xyz, moved_rgb = batch["xyz"].clone(), batch["rgb"].clone()
        moved_xyz[:, -1] += torch.tensor([3.0, -2.0, 1.0])
        moved_rgb[:, -1] = 1.0 - moved_rgb[:, -1]
        g_after, p4_after = model.encode_points(moved_xyz, moved_rgb)
        others = slice(0, -1)
        torch.testing.assert_close(p4_after[:, others], p4_before[:, others])
        change = (g_after[:, others] - g_before[:, others]).abs().amax(dim=-1)
        assert (change > 1e-4).all(), "every other point's G must depend on the moved point"
        global_before = model(batch["xyz"], batch["rgb"])
        global_after = model(moved_xyz, moved_rgb)
        assert not torch.allclose(
            global_before[:, : model.config.value_dim], global_after[:, : model.config.value_dim]
        )


@pytest.mark.parametrize("position_bias", ["fourier", "mlp", "none"])
def test_attention_logits_for_inspection_reproduce_the_attended_features(position_bias):
    """softmax(content + bias) V from attention_logits equals the G the model computes, so what
    evaluator.diagnose reports about the attention is the attention that was trained."""
    torch.manual_seed(0)
    model = GP2E(GP2EConfig(position_bias=position_bias, num_heads=2, key_dim=8, value_dim=8, query_chunk=7))
    batch = make_batch(2, 29)
    content, bias = model.attention_logits(batch["xyz"], batch["rgb"])
    assert content.shape == bias.shape == (2, 2, 29, 29)
    assert (bias.abs().sum() > 0) == (position_bias != "none")
    with torch.no_grad():
        c, _ = model.fused_and_p4(batch["xyz"], batch["rgb"])
        values = model._heads(model.value(c))
        expected, _ = model.encode_points(batch["xyz"], batch["rgb"])
    attended = ((content + bias).softmax(dim=-1) @ values).transpose(1, 2).flatten(2)
    torch.testing.assert_close(attended, expected, atol=1e-5, rtol=1e-4)


def test_gp2e_rejects_bad_options_by_key():
    with pytest.raises(ConfigError, match="key_dim"):
        from_dict(PolicyConfig, {"backbone": "gp2e", "gp2e": {"key_dim": 30, "num_heads": 4}})
    with pytest.raises(ConfigError, match="policy.gp2e.fusion"):
        from_dict(PolicyConfig, {"gp2e": {"fusion": "p1_p4"}}, prefix="policy")
    config = from_dict(
        PolicyConfig, {"backbone": "gp2e", "gp2e": {"fusion": "p2_p3_p4", "position_bias": "mlp"}}
    )
    assert isinstance(build_policy(config, STATE_DIM, ACTION_LOW, ACTION_HIGH).backbone, GP2E)


def test_head_starts_at_the_middle_and_respects_bounds():
    head = TanhMeanHead(16, ACTION_LOW, ACTION_HIGH)
    output_layer = head.mlp[-1]
    assert torch.count_nonzero(output_layer.bias) == 0
    assert output_layer.weight.abs().max() <= 0.01 / math.sqrt(256) + 1e-9  # default init bound x 0.01
    middle = (torch.from_numpy(ACTION_LOW) + torch.from_numpy(ACTION_HIGH)) / 2
    torch.testing.assert_close(head(torch.randn(32, 16)), middle.expand(32, -1), atol=0.01, rtol=0)

    with torch.no_grad():
        output_layer.weight.normal_(std=10.0)
    extreme = torch.cat([torch.full((8, 16), 1e6), torch.full((8, 16), -1e6), torch.randn(8, 16) * 1e4])
    action = head(extreme)
    low, high = torch.from_numpy(ACTION_LOW), torch.from_numpy(ACTION_HIGH)
    assert (action >= low).all() and (action <= high).all()
    assert torch.isclose(action, high).any() and torch.isclose(action, low).any()


def test_policy_mean_is_deterministic_and_act_builds_no_graph():
    policy = build_policy(PolicyConfig(backbone="gp2e"), STATE_DIM, ACTION_LOW, ACTION_HIGH)
    batch = make_batch(4, 30)
    first = policy.act(batch)
    assert not first.requires_grad
    torch.testing.assert_close(policy.act(batch), first, rtol=0, atol=0)
    torch.testing.assert_close(policy(batch).detach(), first, rtol=0, atol=0)


def test_a_chunking_head_predicts_its_chunk_and_acts_on_the_first():
    config = PolicyConfig(backbone="pointnet", action_chunk=4)
    policy = build_policy(config, STATE_DIM, ACTION_LOW, ACTION_HIGH)
    batch = make_batch(3, 32)
    chunk = policy(batch)
    assert chunk.shape == (3, 4, 3)
    low, high = torch.from_numpy(ACTION_LOW), torch.from_numpy(ACTION_HIGH)
    assert bool((chunk >= low).all() and (chunk <= high).all())
    torch.testing.assert_close(policy.act(batch), chunk[:, 0])
    single = build_policy(PolicyConfig(backbone="pointnet"), STATE_DIM, ACTION_LOW, ACTION_HIGH)
    assert single.episode_actor() == single.act_on


class _ScriptedChunks(torch.nn.Module):
    """A chunking policy whose chunk at its t-th call is [t*10 + 0, t*10 + 1, ...] in every dimension."""

    def __init__(self, chunk: int, m: float):
        super().__init__()
        self.head = type("Head", (), {"chunk": chunk})()
        self.chunk_ensemble_m = m
        self.calls = 0

    def forward(self, batch):
        values = self.calls * 10.0 + torch.arange(self.head.chunk, dtype=torch.float32)
        self.calls += 1
        return values[None, :, None].expand(1, self.head.chunk, 2)


@pytest.mark.parametrize("m", [0.0, 0.5])
def test_temporal_ensemble_averages_every_prediction_made_for_the_step(m):
    """Step t averages entry t - s of the chunk predicted at step s, for the last `chunk` steps s,
    weighted exp(-m * i) with i = 0 for the oldest; a new episode starts with no history."""
    from common.policy import TemporalEnsemble

    chunk = 3
    ensemble = TemporalEnsemble(_ScriptedChunks(chunk, m))
    observation = {"xyz": np.zeros((4, 3), np.float32)}
    for step in range(6):
        action = ensemble(observation)
        made_at = list(range(max(0, step - chunk + 1), step + 1))  # oldest first
        predictions = np.array([s * 10.0 + (step - s) for s in made_at])
        weights = np.exp(-m * np.arange(len(made_at)))
        np.testing.assert_allclose(action, np.full(2, weights @ predictions / weights.sum()), rtol=1e-6)
    fresh = TemporalEnsemble(_ScriptedChunks(chunk, m))
    np.testing.assert_allclose(fresh(observation), [0.0, 0.0])


def test_action_chunk_options_are_checked():
    with pytest.raises(ValueError, match="action_chunk must be at least 1"):
        PolicyConfig(action_chunk=0)
    with pytest.raises(ValueError, match="chunk_ensemble_m must be >= 0"):
        PolicyConfig(chunk_ensemble_m=-1.0)
