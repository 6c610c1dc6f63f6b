"""GP2E: the guided self-attention point-cloud backbone of the paper, equations (2)-(4).

    P1 = cat(xyz, rgb)                                  (B, N, 6)
    P2, P3, P4 = pointwise 6->64->128->512, each LayerNorm + ReLU
    C  = concat(P1, P2, P3)                             (Eq. 2, 198 channels)
    G  = softmax(Q_C K_P^T / sqrt(d_k) + B) V_C         (Eq. 4, attention across the N points)
    feature = max over points of concat(G, P4)          (Eq. 3; the state and the head follow it)

The paper leaves several things open. The readings implemented here, and why:

1. Width of C. Eq. 2 concatenates P1, P2, P3 (6 + 64 + 128 = 198 channels); the prose says C "contains
   704 channels", which is concat(P2, P3, P4). Default ``fusion = "p1_p2_p3"``: the equation is the
   precise statement, it matches the authors' own compiled variant, and it keeps P4 out of both sides
   of the attention. ``fusion = "p2_p3_p4"`` gives the 704-channel reading.
2. Which feature feeds which role. Q and V come from C and K from P4, as Eq. 4 and the text say (the
   released compiled file has it the other way round). C and P4 differ in width, so Q, K, V are learned
   linear projections (no bias; a key bias cancels in the softmax): Q and K to ``key_dim`` = d_k, V to
   ``value_dim``, the width of G. Single head by default, since Eq. 4 has one d_k.
3. What is attended over. Softmax over the N points (an N x N map per head), the reading under which
   Eq. 4 can relate far-apart points, which is the module's stated purpose. No output projection,
   residual or normalisation after G: Eq. 4 has none.
4. Similarity. The prose speaks of "cosine similarities"; Eq. 4 is a scaled dot product, implemented as
   written. Normalised vectors would bound the logits to [-1, 1] / sqrt(d_k) and give a near-uniform
   softmax unless a temperature were added that the paper does not mention.
5. The relative position bias B. The cited bias [28] (Swin) is a learned per-head value indexed by the
   offset of two tokens on a grid; points have no grid, so B_ij is a learned function of the offset
   x_i - x_j of the two points' xyz (P1's first three channels, in the observation frame):
   - ``"fourier"`` (default): b_h(d) = sum_m a_hm cos(w_m . d) + c_hm sin(w_m . d), with learned
     frequencies w_m (M x 3) and per-head amplitudes. By cos(u - v) = cos u cos v + sin u sin v and
     sin(u - v) = sin u cos v - cos u sin v this is exactly phi_q(x_i) . phi_k(x_j) with 2M features
     per point, so B is appended to the queries and keys as 2M extra columns. Nothing of size N x N is
     ever built: the fused attention kernel runs without a mask in O(N d) memory, and B costs 2M
     columns of the QK^T product. It is translation invariant and smooth, like a relative-position
     table, and any N works.
   - ``"mlp"``: b_h(d) = W2 ReLU(W1 d + b1) + b2, a function of the offset with no low-rank
     constraint, but it needs the B x H x N x N bias as a float ``attn_mask`` (1.47 GB per fp32
     map at N = 1200, batch 256). It is computed per chunk of ``query_chunk`` queries (the first
     layer is factorised as W1 x_i - W1 x_j, so only the ReLU and W2 run on pairs) and recomputed in
     the backward pass, so the live working set is query_chunk x N x mlp_hidden per sample. A
     training step is about 10x slower than with ``"fourier"`` (single-thread CPU, batch 16,
     N = 1200: 3.3 s against 0.34 s); it is there to check whether the factorised form is enough.
   - ``"none"``: no bias (the ablation).
6. Eq. 3 writes pi(s) = max(concat(G, P4)). The max is over points and per channel, so it equals
   concat(max G, max P4) and the concatenation is never materialised. The state vector and the
   baseline's head then produce the action, as for PointNet; the equation leaves them implicit.
7. Any point count N: nothing is sized by N (the compiled variant's Linear(1200, 3600) over the point
   axis fixed N at 1200). Goal points (rgb = -1) go through like any other point.

Widths (the paper gives none). d_k = 32 with M = 8 frequencies, so queries and keys are 32 + 16 = 48
columns wide, and G is 48 wide, like the queries: the fused CPU kernel only takes q, k and v of one
width (otherwise it falls back to an unfused path about 5x slower), so other settings are zero-padded to
one width, which changes neither the logits nor the kept outputs but costs the padded FLOPs. The
attention's cost is N^2 times that width; measured as single-thread CPU time per training step (batch
64, N = 1200) against PointNet's 0.54 s, the GP2E step was 3.1x at width 64 (d_k 32, M 16, G 64),
2.4x at the default 48 and 2.2x at 32 (d_k 16, M 8, G 32). 48 keeps a 32-wide content match and the
issue's target of at most 3x PointNet's step on two busy CPU cores.

Speed, not semantics (docs/results.md, "Training speed", has what each gained):
- Eq. 3's max of G and Eq. 4's attention are one autograd node (AttentionMaxOverPoints). The max
  passes each channel's gradient to a single point, so the backward pass needs the attention rows of
  at most value_dim points per sample, not all N: it recomputes just those rows (their logits and
  softmax in fp32), which made the attention's backward pass a small part of a step.
- In bf16 on a CPU the forward runs as plain bf16 matmuls over blocks of samples, exp of the logits
  without the softmax's max pass where they are bounded (blocked_attention: faster than the fused
  kernel there).
- The keys and P4's max share one autograd node (KeysAndMaxOverPoints).
Q and V from one matmul on C (a cat of the two weights) gains 1-2 % of a bf16 step since then, so
they stay two projections.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from common.policy.config import GP2EConfig
from common.policy.pointnet import (
    POINT_CHANNELS,
    PointwiseBlock,
    max_and_index_over_points,
    max_over_points,
    point_features,
)

P2_CHANNELS, P3_CHANNELS, P4_CHANNELS = 64, 128, 512
FUSED_CHANNELS = {
    "p1_p2_p3": POINT_CHANNELS + P2_CHANNELS + P3_CHANNELS,
    "p2_p3_p4": P2_CHANNELS + P3_CHANNELS + P4_CHANNELS,
}
POSITION_BIAS_INIT_STD = 0.02
# bf16 attention scores per block of samples: small enough to stay in a CPU core pair's L2/L3 caches
# between the matmuls and the pass that read them (4 MiB per block was slower at 256 and 1,200 points).
BF16_ATTENTION_BLOCK_BYTES = 2 * 1024 * 1024
# Where every logit is at most this in magnitude, exp of the logits themselves can neither overflow nor
# make a row's sum underflow (e^60 is about 1e26, bf16 and fp32 reach 3e38), so the softmax's max
# subtraction, a pass of its own over the N x N scores, can be skipped.
UNSHIFTED_EXP_MAX_LOGIT = 60.0


class AttentionMaxOverPoints(torch.autograd.Function):
    """max over points of softmax(q k^T * scale) v: Eq. 3's max of Eq. 4's G in one node, (B, H, N, d)
    -> (B, H, value width).

    The max passes each channel's gradient to one point, so in the backward pass only those points'
    rows of the attention carry a gradient: one row per channel, value width x N logits per head
    instead of N x N. The backward recomputes just those rows, their logits and softmax in fp32: at
    1,200 points and width 48 a 25th of the full backward's matmuls, and in bf16 more precise than it
    (0.2 % from fp32's gradients). Ties go to one point, as for ``max_over_points``."""

    @staticmethod
    def forward(ctx, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
        heads = q.shape[1]
        attended = attention_output(q, k, v, scale)  # no autograd in here: the fastest forward applies
        peak, index = max_and_index_over_points(attended.flatten(0, 1))
        peak, index = peak.unflatten(0, (-1, heads)), index.unflatten(0, (-1, heads))
        ctx.scale = scale
        ctx.save_for_backward(q, k, v, index)
        return peak

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_peak: torch.Tensor):
        q, k, v, index = ctx.saved_tensors
        wide = torch.promote_types(q.dtype, torch.float32)
        row_index = index.unsqueeze(-1).expand(*index.shape, q.shape[-1])
        # (B, H, width, d): the row each channel's max is in, times the scale (so it serves dK as well)
        scaled_rows = q.gather(2, row_index).mul_(ctx.scale)
        weights = torch.softmax(scaled_rows.to(wide) @ k.transpose(-1, -2).to(wide), dim=-1)
        values = v.transpose(-1, -2).to(wide, memory_format=torch.contiguous_format, copy=True)  # V's columns
        pooled = torch.linalg.vecdot(weights, values).unsqueeze(-1)  # the forward's peaks, in fp32
        grad_values = weights.mul_(grad_peak.to(wide).unsqueeze(-1))  # dV^T, each channel from its row
        grad_scores = values.sub_(pooled).mul_(grad_values).to(q.dtype)  # dS = P * (dP - rowsum(dO * O))
        grad_k = grad_scores.transpose(-1, -2) @ scaled_rows
        grad_rows = (grad_scores @ k).mul_(ctx.scale)
        # index_put_ rather than scatter_add_: it has a deterministic CUDA kernel (trainer.deterministic)
        rows = flat_point_rows(index.flatten(0, 1), q.shape[2]).flatten()
        grad_q = torch.zeros(q.shape, dtype=q.dtype, device=q.device)  # contiguous, whatever q's layout
        grad_q.view(-1, q.shape[-1]).index_put_((rows,), grad_rows.flatten(0, 2), accumulate=True)
        return grad_q, grad_k, grad_values.transpose(-1, -2).to(v.dtype), None


def flat_point_rows(index: torch.Tensor, points: int) -> torch.Tensor:
    """Rows of a (samples * points, C) view picked by per-sample point indices (samples, K)."""
    return torch.arange(index.shape[0], device=index.device).unsqueeze(1) * points + index


def attention_output(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """softmax(q k^T * scale + bias) v. Outside autograd, without a bias, in bf16 on a CPU and with
    logits bounded so that exp needs no max subtraction: blocked_attention; else the fused kernel."""
    needs_grad = torch.is_grad_enabled() and any(x.requires_grad for x in (q, k, v))
    if (bias is None and not needs_grad and q.dtype == torch.bfloat16 and q.device.type == "cpu"
            and logits_are_bounded(q, k, scale)):
        return blocked_attention(q, k, v, scale)
    return padded_attention_kernel(q, k, v, scale, bias)


def logits_are_bounded(q: torch.Tensor, k: torch.Tensor, scale: float) -> bool:
    """Every |q_i . k_j| * scale <= UNSHIFTED_EXP_MAX_LOGIT, by Cauchy-Schwarz on the largest norms."""
    q_norm, k_norm = (torch.linalg.vector_norm(x, dim=-1, dtype=torch.float32).amax(-1) for x in (q, k))
    return bool((q_norm * k_norm).max() * scale <= UNSHIFTED_EXP_MAX_LOGIT)


def blocked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
    """softmax(q k^T * scale) v as plain matmuls, a block of samples at a time, for bounded logits.

    On a CPU with AVX-512 BF16 but no AMX the fused kernel gains only about 1.4x from bf16, while bf16
    matmuls run at about 4x fp32; each block's N x N scores stay in cache between the two matmuls. Per
    block: E = exp(q k^T * scale) without the softmax's max pass, and one matmul E [v | 1], whose last
    column is the softmax's denominator. The scores are rounded to the inputs' dtype (the fused kernel
    keeps them in fp32): 1.5-2x its error against fp32 in bf16."""
    scaled_q, keys, values = (q * scale).flatten(0, -3), k.flatten(0, -3), v.flatten(0, -3)
    width = values.shape[-1]
    values_and_ones = torch.cat([values, values.new_ones(*values.shape[:-1], 1)], dim=-1)
    sums = values.new_empty(*scaled_q.shape[:-1], width + 1)  # softmax numerators | denominator
    block = samples_per_block(scaled_q)
    for start in range(0, scaled_q.shape[0], block):
        rows = slice(start, start + block)
        weights = torch.bmm(scaled_q[rows], keys[rows].transpose(1, 2)).exp_()
        torch.bmm(weights, values_and_ones[rows], out=sums[rows])
    return (sums[..., :width] / sums[..., width:]).view(*q.shape[:-1], width)


def samples_per_block(q: torch.Tensor) -> int:
    """How many (sample, head) rows of blocked_attention's N x N scores fit BF16_ATTENTION_BLOCK_BYTES."""
    points = q.shape[-2]
    return max(1, BF16_ATTENTION_BLOCK_BYTES // (points * points * q.element_size()))


def padded_attention_kernel(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, bias: torch.Tensor | None = None
) -> torch.Tensor:
    """scaled_dot_product_attention with q/k or v zero-padded to one width so the fused kernels apply."""
    qk_width, v_width = q.shape[-1], v.shape[-1]
    if qk_width < v_width:
        q = F.pad(q, (0, v_width - qk_width))
        k = F.pad(k, (0, v_width - qk_width))
    elif v_width < qk_width:
        v = F.pad(v, (0, qk_width - v_width))
    return F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=scale)[..., :v_width]


def compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype a matmul on ``x`` runs in: the autocast dtype where autocast is on."""
    kind = x.device.type
    return torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else x.dtype


class KeysAndMaxOverPoints(torch.autograd.Function):
    """P4 -> (keys P4 W^T, max of P4 over points) in one node.

    Both read P4, so autograd would sum two full-size gradients of P4, one of them the max pool's: a
    tensor of zeros with one entry per channel. Here the keys' gradient is computed and the max's B x C
    entries are added into it in place, which saves writing and reading two B x N x 512 tensors per step
    (about a tenth of a bf16 training step on a CPU, where those passes are bound by memory bandwidth)."""

    @staticmethod
    def forward(ctx, p4: torch.Tensor, weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w = weight.to(compute_dtype(p4))
        keys = p4.to(w.dtype) @ w.t()
        peak, index = max_and_index_over_points(p4)
        ctx.save_for_backward(p4, w, index)
        ctx.weight_dtype = weight.dtype
        return keys, peak

    @staticmethod
    def backward(ctx, grad_keys: torch.Tensor, grad_peak: torch.Tensor):
        p4, w, index = ctx.saved_tensors
        batch, points, channels = p4.shape
        grad_keys = grad_keys.reshape(batch * points, -1).to(w.dtype)  # one mm each, below
        grad_p4 = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_p4 = (grad_keys @ w).to(p4.dtype)
            rows = flat_point_rows(index, points)
            flat = rows * channels + torch.arange(channels, device=p4.device)
            grad_p4.view(-1).index_put_((flat.flatten(),), grad_peak.to(p4.dtype).flatten(), accumulate=True)
            grad_p4 = grad_p4.view(batch, points, channels)
        if ctx.needs_input_grad[1]:
            grad_weight = (grad_keys.t() @ p4.flatten(0, 1).to(w.dtype)).to(ctx.weight_dtype)
        return grad_p4, grad_weight


class FourierRelativeBias(nn.Module):
    """b_h(x_i - x_j) as a learned Fourier series, returned as query and key columns whose dot is B."""

    def __init__(self, num_heads: int, num_frequencies: int, init_scale: float,
                 amplitude_std: float = POSITION_BIAS_INIT_STD) -> None:
        super().__init__()
        self.frequencies = nn.Parameter(torch.randn(num_frequencies, 3) * init_scale)
        self.cos_amplitude = nn.Parameter(torch.randn(num_heads, num_frequencies) * amplitude_std)
        self.sin_amplitude = nn.Parameter(torch.randn(num_heads, num_frequencies) * amplitude_std)

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3) -> query columns (B, H, N, 2M) and key columns (B, H, N, 2M)."""
        with torch.autocast(xyz.device.type, enabled=False):  # phases of several radians need fp32
            phase = (xyz.float() @ self.frequencies.t()).unsqueeze(1)  # (B, 1, N, M)
            cos, sin = phase.cos(), phase.sin()
        a = self.cos_amplitude[None, :, None, :]
        c = self.sin_amplitude[None, :, None, :]
        query_columns = torch.cat([a * cos + c * sin, a * sin - c * cos], dim=-1)
        key_columns = torch.cat([cos, sin], dim=-1).expand(-1, a.shape[1], -1, -1)
        return query_columns, key_columns

    def dense(self, xyz: torch.Tensor) -> torch.Tensor:
        """The same bias as an explicit (B, H, N, N) tensor; for tests and inspection only."""
        offset = xyz[:, :, None, :] - xyz[:, None, :, :]
        phase = (offset @ self.frequencies.t()).unsqueeze(1)  # (B, 1, N, N, M)
        a = self.cos_amplitude[None, :, None, None, :]
        c = self.sin_amplitude[None, :, None, None, :]
        return (a * phase.cos() + c * phase.sin()).sum(-1)


class MLPRelativeBias(nn.Module):
    """b_h(x_i - x_j) = W2 ReLU(W1 (x_i - x_j) + b1) + b2, evaluated for a block of queries."""

    def __init__(self, num_heads: int, hidden: int) -> None:
        super().__init__()
        self.first = nn.Linear(3, hidden)
        self.second = nn.Linear(hidden, num_heads)

    def forward(self, query_xyz: torch.Tensor, key_xyz: torch.Tensor) -> torch.Tensor:
        """(B, Q, 3), (B, N, 3) -> bias (B, H, Q, N)."""
        query_part = self.first(query_xyz)  # W1 x_i + b1
        key_part = F.linear(key_xyz, self.first.weight)  # W1 x_j
        hidden = F.relu(query_part[:, :, None, :] - key_part[:, None, :, :])
        return self.second(hidden).permute(0, 3, 1, 2)


class GP2E(nn.Module):
    """(xyz, rgb) of shape (B, N, 3) each -> global feature (B, value_dim + 512)."""

    def __init__(self, config: GP2EConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or GP2EConfig()
        self.p2 = PointwiseBlock(POINT_CHANNELS, P2_CHANNELS)
        self.p3 = PointwiseBlock(P2_CHANNELS, P3_CHANNELS)
        self.p4 = PointwiseBlock(P3_CHANNELS, P4_CHANNELS)
        fused = FUSED_CHANNELS[config.fusion]
        self.query = nn.Linear(fused, config.key_dim, bias=False)
        self.key = nn.Linear(P4_CHANNELS, config.key_dim, bias=False)
        self.value = nn.Linear(fused, config.value_dim, bias=False)
        self.num_heads = config.num_heads
        self.scale = 1.0 / math.sqrt(config.key_dim // config.num_heads)
        self.position_bias: FourierRelativeBias | MLPRelativeBias | None = None
        if config.position_bias == "fourier":
            self.position_bias = FourierRelativeBias(
                config.num_heads, config.fourier_frequencies, config.fourier_init_scale,
                config.position_bias_init_std,
            )
        elif config.position_bias == "mlp":
            self.position_bias = MLPRelativeBias(config.num_heads, config.mlp_hidden)
        self.feature_dim = config.value_dim + P4_CHANNELS

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, H * d) -> (B, H, N, d)."""
        batch, points, _ = x.shape
        return x.view(batch, points, self.num_heads, -1).transpose(1, 2)

    def _attend_mlp_chunk(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, query_xyz: torch.Tensor, xyz: torch.Tensor
    ) -> torch.Tensor:
        bias = self.position_bias(query_xyz, xyz).to(q.dtype)
        return attention_output(q, k, v, self.scale, bias)

    def attention(self, c: torch.Tensor, p4: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """Eq. 4: G (B, N, value_dim) from C (queries, values) and P4 (keys)."""
        return self._attend(c, self.key(p4), xyz).transpose(1, 2).flatten(2)

    def _queries_keys_values(
        self, c: torch.Tensor, keys: torch.Tensor, xyz: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q, k, v (B, H, N, width) from C and the projected keys, with the Fourier bias's columns."""
        q, k, v = self._heads(self.query(c)), self._heads(keys), self._heads(self.value(c))
        if isinstance(self.position_bias, FourierRelativeBias):
            query_columns, key_columns = self.position_bias(xyz)
            # Pre-multiplied by 1/scale so that the kernel's scaling leaves B itself in the logits.
            q = torch.cat([q, (query_columns / self.scale).to(q.dtype)], dim=-1)
            k = torch.cat([k, key_columns.to(k.dtype)], dim=-1)
        return q, k, v

    def _attend(self, c: torch.Tensor, keys: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """G (B, H, N, value width) from C and the projected keys."""
        q, k, v = self._queries_keys_values(c, keys, xyz)
        if not isinstance(self.position_bias, MLPRelativeBias):
            return attention_output(q, k, v, self.scale)
        chunk = self.config.query_chunk
        blocks = []
        for start in range(0, q.shape[2], chunk):
            args = (q[:, :, start : start + chunk], k, v, xyz[:, start : start + chunk], xyz)
            if torch.is_grad_enabled():
                blocks.append(checkpoint(self._attend_mlp_chunk, *args, use_reentrant=False))
            else:
                blocks.append(self._attend_mlp_chunk(*args))
        return torch.cat(blocks, dim=2)

    def fused_and_p4(self, xyz: torch.Tensor, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """C of Eq. 2 (queries and values) and P4 (keys, and the other half of Eq. 3's max)."""
        p1 = point_features(xyz, rgb)
        p2 = self.p2(p1)
        p3 = self.p3(p2)
        p4 = self.p4(p3)
        if self.config.fusion == "p1_p2_p3":
            return torch.cat([p1.to(p2.dtype), p2, p3], dim=-1), p4  # one dtype: no fp32 C under autocast
        return torch.cat([p2, p3, p4], dim=-1), p4

    def encode_points(self, xyz: torch.Tensor, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point G (B, N, value_dim) and P4 (B, N, 512), before the max of Eq. 3."""
        c, p4 = self.fused_and_p4(xyz, rgb)
        return self.attention(c, p4, xyz), p4

    @torch.no_grad()
    def attention_logits(self, xyz: torch.Tensor, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 4's logits as explicit (B, H, N, N) tensors: the content term Q K^T / sqrt(d_k) and the
        position bias B (zeros without one). For inspecting what the attention learned, not for training."""
        c, p4 = self.fused_and_p4(xyz, rgb)
        content = self._heads(self.query(c)) @ self._heads(self.key(p4)).transpose(-1, -2) * self.scale
        if isinstance(self.position_bias, FourierRelativeBias):
            bias = self.position_bias.dense(xyz)
        elif isinstance(self.position_bias, MLPRelativeBias):
            bias = self.position_bias(xyz, xyz)
        else:
            bias = torch.zeros_like(content)
        return content, bias.to(content.dtype)

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
        c, p4 = self.fused_and_p4(xyz, rgb)
        keys, p4_max = KeysAndMaxOverPoints.apply(p4, self.key.weight)
        if isinstance(self.position_bias, MLPRelativeBias):
            g_max = max_over_points(self._attend(c, keys, xyz).transpose(1, 2).flatten(2))
        else:
            q, k, v = self._queries_keys_values(c, keys, xyz)
            g_max = AttentionMaxOverPoints.apply(q, k, v, self.scale).flatten(1)
        return torch.cat([g_max, p4_max], dim=-1)
