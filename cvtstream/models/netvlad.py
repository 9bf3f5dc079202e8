"""NetVLAD with context gating, laid out as the released CVTNet's ``NetVLADLoupe``.

Parameter names, shapes and the arithmetic follow the release, so its checkpoints load strictly
and give its numbers: soft assignment over K clusters with ``cluster_biases`` (the release turns
batch norm off), residuals against ``cluster_weights2``, intra- then L2-normalisation of the
D-major flattened [D, K] matrix, projection by ``hidden1_weights`` and gating
``x * sigmoid(x W + b)``. ``bn2`` is built and saved but never used, as released.

Two deliberate differences, neither visible in the state_dict: ``forward`` takes tokens
[B, N, D] (the release takes [B, D, N, 1] and transposes; that layout is accepted too), and with
bf16 weights the softmax, the normalisations and the gate run in fp32.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class GatingContext(nn.Module):
    """Context gating ``x * sigmoid(x W + b)`` (the release's batch-norm branch is off)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.gating_weights = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.gating_biases = nn.Parameter(torch.randn(dim) / math.sqrt(dim))

    def forward(self, x: Tensor) -> Tensor:
        """``x`` [B, dim] in the weights' dtype; returns fp32."""
        gates = torch.matmul(x, self.gating_weights).float() + self.gating_biases.float()
        return x.float() * torch.sigmoid(gates)


class NetVLADLoupe(nn.Module):
    """NetVLAD pooling of N local features of size D into one ``output_dim`` vector."""

    def __init__(
        self, feature_size: int, max_samples: int, cluster_size: int = 64, output_dim: int = 256
    ) -> None:
        super().__init__()
        self.feature_size = feature_size
        self.max_samples = max_samples
        self.cluster_size = cluster_size
        self.output_dim = output_dim
        scale = 1.0 / math.sqrt(feature_size)
        self.cluster_weights = nn.Parameter(torch.randn(feature_size, cluster_size) * scale)
        self.cluster_weights2 = nn.Parameter(torch.randn(1, feature_size, cluster_size) * scale)
        self.hidden1_weights = nn.Parameter(
            torch.randn(cluster_size * feature_size, output_dim) * scale
        )
        self.cluster_biases = nn.Parameter(torch.randn(cluster_size) * scale)
        # Present in every released checkpoint, used by no released forward.
        self.bn2 = nn.BatchNorm1d(output_dim)
        self.context_gating = GatingContext(output_dim)

    def forward(self, x: Tensor, scale: Tensor | None = None) -> Tensor:
        """Tokens [B, N, D] (or the release's [B, D, N, 1]) -> [B, output_dim] fp32, not normed.

        ``scale`` [B, N, 1] multiplies each token first (pooling ``x * scale``) without a pass
        over ``x``: the caller's per-token L2 normalisation folds in here. The aggregation runs
        in ``x``'s dtype: fp32 tokens give fp32 residuals, which matter where the two terms of
        a residual nearly cancel.
        """
        if x.dim() == 4:
            x = x.flatten(2).transpose(1, 2)
        dtype = self.cluster_weights.dtype
        logits = torch.matmul(x.to(dtype), self.cluster_weights).float()
        if scale is not None:
            logits = logits * scale
        assign = torch.softmax(logits + self.cluster_biases.float(), dim=-1)  # [B, N, K]
        # Residual sums: sum_n a_nk (x_n - c_k) = (x^T a)_dk - (sum_n a_nk) c_dk.
        centres = assign.sum(dim=-2, keepdim=True) * self.cluster_weights2.float()  # [B, D, K]
        weights = assign if scale is None else assign * scale
        # (a^T x)^T, not x^T a: the same numbers, and 3x faster here (no transposed big operand).
        pooled = torch.matmul(weights.to(x.dtype).transpose(1, 2), x).transpose(1, 2)
        vlad = pooled.float() - centres
        vlad = F.normalize(vlad, p=2.0, dim=1)  # intra-normalisation, per cluster
        vlad = F.normalize(vlad.flatten(1), p=2.0, dim=1)  # D-major [D, K] -> D*K
        out = torch.matmul(vlad.to(dtype), self.hidden1_weights)
        gated: Tensor = self.context_gating(out)
        return gated
