"""The fused bf16 LayerNorm + ReLU CPU kernel: same function as PyTorch's ops, gradients summed in fp32."""

from __future__ import annotations

import logging

import pytest
import torch
import torch.nn.functional as F

import common.policy.pointnet as pointnet
from common.policy import layer_norm_relu
from common.policy.layer_norm_relu import (
    LayerNormReLU,
    LayerNormReLUBuildError,
    build_library,
    fused_layer_norm_relu_applies,
    library_path,
    native_library,
)
from common.policy.pointnet import LAYER_NORM_EPS, PointwiseBlock

BF16_STEP = 2.0**-8  # relative spacing of bf16 numbers


def relative_error(value: torch.Tensor, reference: torch.Tensor) -> float:
    return ((value.float() - reference).norm() / reference.norm()).item()


def inputs(rows: int, channels: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    x = (torch.randn(rows, channels, generator=generator) * 3 + 0.5).bfloat16()
    weight = torch.rand(channels, generator=generator) + 0.5
    bias = torch.randn(channels, generator=generator) * 0.3
    grad = torch.randn(rows, channels, generator=generator).bfloat16()
    return x, weight, bias, grad


def fp32_reference(x, weight, bias, grad):
    """PyTorch's ops in fp32 on the same (bf16-valued) numbers: output and the three gradients."""
    x32 = x.float().requires_grad_()
    weight32, bias32 = weight.clone().requires_grad_(), bias.clone().requires_grad_()
    out = F.relu(F.layer_norm(x32, x.shape[-1:], weight32, bias32, LAYER_NORM_EPS))
    out.backward(grad.float())
    return out.detach(), x32.grad, weight32.grad, bias32.grad


def fused(x, weight, bias, grad):
    x = x.clone().requires_grad_()
    weight, bias = weight.clone().requires_grad_(), bias.clone().requires_grad_()
    out = LayerNormReLU.apply(x, weight, bias, LAYER_NORM_EPS)
    out.backward(grad)
    return out.detach(), x.grad, weight.grad, bias.grad


@pytest.fixture
def kernel():
    library = native_library()
    assert library is not None, "the kernel did not build: see the warning logged by native_library()"
    return library


def test_forward_is_layer_norm_then_relu_rounded_once_to_bf16(kernel):
    x, weight, bias, grad = inputs(5000, 96)
    reference, *_ = fp32_reference(x, weight, bias, grad)
    out, *_ = fused(x, weight, bias, grad)
    assert out.dtype == torch.bfloat16 and out.shape == x.shape
    # within one rounding of the fp32 result; the fp32 statistics differ from PyTorch's in the last bit,
    # which can move a pre-activation within 1e-6 of zero to the other side of the ReLU
    assert torch.all((out.float() - reference).abs() <= BF16_STEP * reference.abs() + 1e-5)
    assert (out == 0).float().mean().item() > 0.2  # the ReLU did cut


def test_gradients_match_fp32_with_weight_and_bias_summed_in_fp32(kernel):
    # 40,000 rows: where PyTorch's bf16 LayerNorm backward's bf16 sums drift by tens of percent
    x, weight, bias, grad = inputs(40_000, 64, seed=1)
    _, grad_x32, grad_weight32, grad_bias32 = fp32_reference(x, weight, bias, grad)
    _, grad_x, grad_weight, grad_bias = fused(x, weight, bias, grad)
    assert grad_x.dtype == torch.bfloat16 and grad_weight.dtype == grad_bias.dtype == torch.float32
    assert relative_error(grad_x, grad_x32) < 4e-3  # one bf16 rounding of each element
    # fp32 sums; what is left is where a pre-activation within 1e-6 of zero falls on the other side of
    # the ReLU than in PyTorch's fp32 ops (PyTorch's bf16 ops: 0.11 here)
    assert relative_error(grad_weight, grad_weight32) < 1e-3
    assert relative_error(grad_bias, grad_bias32) < 1e-3


def test_one_and_two_threads_agree(kernel):
    x, weight, bias, grad = inputs(3001, 128, seed=2)  # rows not divisible by the thread count
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = fused(x, weight, bias, grad)
        torch.set_num_threads(2)
        double = fused(x, weight, bias, grad)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(single[0], double[0]) and torch.equal(single[1], double[1])  # rows are independent
    for one, two in zip(single[2:], double[2:], strict=True):
        torch.testing.assert_close(one, two, rtol=2e-4, atol=1e-4)  # fp32 sums in another order


def test_three_dimensional_input_and_a_non_contiguous_gradient(kernel):
    x, weight, bias, _ = inputs(2 * 300, 64, seed=3)
    x = x.view(2, 300, 64)
    wide_grad = torch.randn(2, 300, 128).bfloat16()
    grad = wide_grad[..., :64]  # as a slice of cat's gradient arrives
    assert not grad.is_contiguous()
    out, grad_x, grad_weight, grad_bias = fused(x, weight, bias, grad)
    reference = fp32_reference(x, weight, bias, grad.contiguous())
    assert out.shape == x.shape and grad_x.shape == x.shape
    assert relative_error(grad_x, reference[1]) < 4e-3
    assert relative_error(grad_weight, reference[2]) < 1e-3
    assert relative_error(grad_bias, reference[3]) < 1e-3


def test_pointwise_block_takes_the_kernel_in_bf16_and_pytorch_ops_otherwise(kernel, monkeypatch):
    torch.manual_seed(4)
    block = PointwiseBlock(6, 64)
    points = torch.randn(8, 500, 6)

    def run(amp: bool):
        block.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
            out = block(points)
        out.float().square().mean().backward()
        return out.detach(), block[1].weight.grad.clone(), block[1].bias.grad.clone()

    norm = block[1]
    assert fused_layer_norm_relu_applies(torch.zeros(1, 64, dtype=torch.bfloat16), norm.weight, norm.bias)
    assert not fused_layer_norm_relu_applies(torch.zeros(1, 64), norm.weight, norm.bias)
    fp32_out, fp32_weight_grad, fp32_bias_grad = run(amp=False)
    fused_out, fused_weight_grad, fused_bias_grad = run(amp=True)
    monkeypatch.setattr(pointnet, "fused_layer_norm_relu_applies", lambda *_: False)
    torch_out, _, _ = run(amp=True)
    assert fused_out.dtype == torch_out.dtype == torch.bfloat16
    # the same function: both within a couple of bf16 roundings of fp32
    for out in (fused_out, torch_out):
        assert relative_error(out, fp32_out) < 1e-2
    # the LayerNorm gradients within 0.2 % of fp32's (PyTorch's bf16 ops here: 18 % and 32 %)
    assert relative_error(fused_weight_grad, fp32_weight_grad) < 1e-2
    assert relative_error(fused_bias_grad, fp32_bias_grad) < 1e-2


@pytest.fixture
def fresh_library_state(monkeypatch, tmp_path):
    """An empty project cache and no remembered library, restored afterwards."""
    monkeypatch.setenv("GP2E_CACHE_DIR", str(tmp_path))
    native_library.cache_clear()
    yield tmp_path
    native_library.cache_clear()


def test_build_goes_into_the_cache_keyed_by_this_cpu(fresh_library_state, monkeypatch):
    built = build_library()
    assert built == library_path() and built.is_file() and built.parent.parent == fresh_library_state
    assert not list(built.parent.glob(".*.tmp"))  # compiled to a temp file, then renamed
    monkeypatch.setattr(layer_norm_relu, "cpu_feature_flags", lambda: "sse2")
    assert library_path() != built  # another CPU in a shared home builds its own


def test_without_gcc_the_block_falls_back_to_pytorch_after_one_warning(
    fresh_library_state, monkeypatch, caplog
):
    monkeypatch.setattr(layer_norm_relu.shutil, "which", lambda _name: None)
    with pytest.raises(LayerNormReLUBuildError, match="gcc is missing"):
        build_library()
    with caplog.at_level(logging.WARNING, logger=layer_norm_relu.__name__):
        assert native_library() is None
        block = PointwiseBlock(6, 32)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = block(torch.randn(2, 50, 6))
        native_library()
    assert out.dtype == torch.bfloat16 and torch.all(out >= 0)
    warnings = [record for record in caplog.records if "kernel unavailable" in record.getMessage()]
    assert len(warnings) == 1 and "gcc is missing" in warnings[0].getMessage()
