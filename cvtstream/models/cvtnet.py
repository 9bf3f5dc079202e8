"""CVTNet (Ma et al., IEEE TII 2023) with the released module tree and a faster forward.

Module names, registration order and parameter shapes are those of the authors' release
(BIT-MJY/CVTNet ``modules/cvtnet.py``), so ``state_dict()`` has the same 136 keys in the same
order and a released checkpoint loads with ``strict=True``. The arithmetic is the release's; only
the way it is computed differs:

* attention (the cross-view ``MultiHeadAttention`` and the per-view transformer encoder layer)
  runs through ``F.scaled_dot_product_attention`` instead of matmul/softmax/matmul;
* everything stays token-major [B, W, C] after the convolutions (channels_last convolutions end
  in exactly that layout), so no permute copies sit between the stages;
* the last two image rows, which reach no output, are not convolved;
* ``Norm`` is one ``native_layer_norm`` pass plus a rescale, linear/conv + ReLU are single
  oneDNN calls, NetVLAD's input is written in place and its L2 normalisation folded in, and the
  two released calls of ``net_vlad_ri`` (RIV and BEV) run as one batch;
* with bf16 (see :func:`prepare_for_inference`) the matmuls run in bf16 while the column
  convolutions, the residual stream, ``Norm``, the L2 normalisations and NetVLAD's softmax,
  gate and residual subtraction stay in fp32.

The released quirk is kept by default: the BEV global descriptor goes through ``net_vlad_ri``
and ``net_vlad_bev`` is never used (upstream issue 9). ``bev_head="corrected"`` sends BEV
through ``net_vlad_bev``, for models trained that way.
"""

from __future__ import annotations

import math
from typing import get_args

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cvtstream.choices import BevHead
from cvtstream.errors import ModelError
from cvtstream.models.netvlad import NetVLADLoupe

BEV_HEADS: tuple[BevHead, ...] = get_args(BevHead)
INPUT_HEIGHTS = (32, 64)
CHANNELS = 10  # 5 range-view + 5 bird's-eye-view layers
WIDTH = 900
DIM = 768
D_MODEL = 256
HEADS = 4


class Norm(nn.Module):
    """The release's ``Norm``: ``alpha * (x - mean) / (std + eps) + bias``, unbiased std.

    Not ``nn.LayerNorm``: the std is unbiased and eps is added to it, not to the variance.
    Computed in fp32 (returned in fp32). Fused, it is one ``native_layer_norm`` pass plus one
    per-token rescale instead of six passes over the tensor.
    """

    def __init__(self, d_model: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.size = d_model
        self.fused = False
        self.alpha = nn.Parameter(torch.ones(d_model))
        self.bias = nn.Parameter(torch.zeros(d_model))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        x = x.float()
        alpha, bias = self.alpha.float(), self.bias.float()
        unbias = math.sqrt(self.size / (self.size - 1))  # std_unbiased = unbias * std_biased
        if self.fused:
            # native_layer_norm gives alpha * (x - mean) * rstd with rstd = 1 / std_biased; the
            # release divides by (unbias / rstd + eps) instead, i.e. multiplies by
            # rstd / (unbias + eps * rstd). Its eps of 1e-30 only guards constant tokens.
            normed, _, rstd = torch.native_layer_norm(x, [self.size], alpha, None, 1e-30)
            return torch.addcmul(bias, normed, (unbias + self.eps * rstd).reciprocal())
        centred = x - x.mean(dim=-1, keepdim=True)
        std = torch.linalg.vector_norm(centred, dim=-1, keepdim=True) / math.sqrt(self.size - 1)
        return torch.addcmul(bias, centred / (std + self.eps), alpha)


def _fusion_ops_available() -> bool:
    """oneDNN's fused linear/conv + ReLU ops (what inductor uses on CPU), if this torch has them."""
    try:
        return bool(torch.backends.mkldnn.is_available()) and all(  # type: ignore[no-untyped-call]
            callable(getattr(torch.ops.mkldnn, name))
            for name in ("_linear_pointwise", "_convolution_pointwise")
        )
    except (AttributeError, RuntimeError):
        return False


def _linear(x: Tensor, weight: Tensor, bias: Tensor | None, relu: bool, fused: bool) -> Tensor:
    """``x @ W^T + b`` (then ReLU), as one oneDNN call when fused; ``x`` is cast to W's dtype."""
    x = x.to(weight.dtype)
    if fused:
        out: Tensor = torch.ops.mkldnn._linear_pointwise(
            x, weight, bias, "relu" if relu else "none", [], ""
        )
        return out
    y = F.linear(x, weight, bias)
    return F.relu(y) if relu else y


class MultiHeadAttention(nn.Module):
    """The release's cross-view attention (q/k/v/out projections, scaled softmax), via SDPA."""

    def __init__(self, heads: int, d_model: int) -> None:
        super().__init__()
        self.d_model = d_model
        self.d_k = d_model // heads
        self.h = heads
        self.fused = False
        # Registration order is the release's (q, v, k, out): it fixes the state_dict order.
        self.q_linear = nn.Linear(d_model, d_model)
        self.v_linear = nn.Linear(d_model, d_model)
        self.k_linear = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)

    def _project(self, x: Tensor, layer: nn.Linear) -> Tensor:
        b = x.shape[0]
        y = _linear(x, layer.weight, layer.bias, False, self.fused)
        return y.view(b, -1, self.h, self.d_k).transpose(1, 2)

    def forward(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """[B, Nq, d], [B, Nk, d], [B, Nk, d] -> [B, Nq, d] in the weights' dtype."""
        b = q.shape[0]
        att = F.scaled_dot_product_attention(
            self._project(q, self.q_linear),
            self._project(k, self.k_linear),
            self._project(v, self.v_linear),
        )
        merged = att.transpose(1, 2).reshape(b, -1, self.d_model)
        return _linear(merged, self.out.weight, self.out.bias, False, self.fused)


class FeedForward(nn.Module):
    """``linear_2(relu(linear_1(x)))``, d_model -> 1024 -> d_model (dropout 0 in the release)."""

    def __init__(self, d_model: int, d_ff: int = 1024) -> None:
        super().__init__()
        self.fused = False
        self.linear_1 = nn.Linear(d_model, d_ff)
        self.linear_2 = nn.Linear(d_ff, d_model)

    def forward(self, x: Tensor) -> Tensor:
        l1, l2 = self.linear_1, self.linear_2
        h = _linear(x, l1.weight, l1.bias, True, self.fused)
        return _linear(h, l2.weight, l2.bias, False, self.fused)


class _SelfAttention(nn.Module):
    """``nn.MultiheadAttention``'s parameters (packed in_proj, out_proj), computed with SDPA."""

    def __init__(self, d_model: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.fused = False
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, x: Tensor) -> Tensor:
        """Self-attention over tokens [B, N, d]."""
        b, n, d = x.shape
        qkv = _linear(x, self.in_proj_weight, self.in_proj_bias, False, self.fused)
        qkv = qkv.view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        merged = att.transpose(1, 2).reshape(b, n, d)
        return _linear(merged, self.out_proj.weight, self.out_proj.bias, False, self.fused)


class _EncoderLayer(nn.Module):
    """``nn.TransformerEncoderLayer`` as the release configures it: post-norm, ReLU, dropout 0."""

    def __init__(self, d_model: int, heads: int, d_ff: int) -> None:
        super().__init__()
        self.fused = False
        self.self_attn = _SelfAttention(d_model, heads)
        self.linear1 = nn.Linear(d_model, d_ff)
        self.linear2 = nn.Linear(d_ff, d_model)
        self.norm1 = nn.LayerNorm(d_model, eps=1e-5)
        self.norm2 = nn.LayerNorm(d_model, eps=1e-5)

    def forward(self, x: Tensor) -> Tensor:
        # LayerNorm takes bf16 input with fp32 weights and normalises in fp32 inside.
        x = self.norm1(x + self.self_attn(x))
        l1, l2 = self.linear1, self.linear2
        h = _linear(x, l1.weight, l1.bias, True, self.fused)
        out: Tensor = self.norm2(x + _linear(h, l2.weight, l2.bias, False, self.fused))
        return out


class _Encoder(nn.Module):
    """Stands where the release has ``nn.TransformerEncoder(layer, num_layers=1)``."""

    def __init__(self, d_model: int, heads: int, d_ff: int, num_layers: int = 1) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [_EncoderLayer(d_model, heads, d_ff) for _ in range(num_layers)]
        )

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x)
        return x


def _conv(c_in: int, c_out: int, k: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, kernel_size=(k, 1), stride=(stride, 1), bias=False)


class FeatureExtractor(nn.Module):
    """One view's branch (the release's ``featureExtracter_RI_BEV``): [B, 5, H, W] -> [B, W, 256].

    Column convolutions squeeze the H rows to one, ``convLast1`` + a transformer encoder layer
    over the W columns, and ``convLast2`` on their concatenation. The release returns
    [B, 256, W, 1]; this returns the same numbers as tokens [B, W, 256].
    """

    def __init__(self, channels: int = 5, input_height: int = 32) -> None:
        super().__init__()
        if input_height not in INPUT_HEIGHTS:
            raise ModelError(f"input_height must be one of {INPUT_HEIGHTS}, not {input_height}")
        self.input_height = input_height
        self.fused = False
        # The release's comment for 64-row KITTI images: conv0 halves H first.
        self.conv0: nn.Conv2d | None = _conv(channels, 8, 2, 2) if input_height == 64 else None
        self.conv1 = _conv(8 if input_height == 64 else channels, 16, 2, 2)
        self.conv1_add = _conv(16, 16, 5)
        self.conv2 = _conv(16, 32, 3)
        self.conv3 = _conv(32, 64, 3)
        self.conv4 = _conv(64, 64, 3)
        self.conv5 = _conv(64, 128, 3)
        self.conv6 = _conv(128, 128, 3)
        self.conv7 = _conv(128, 128, 1, 2)
        self.transformer_encoder = _Encoder(128, 4, 1024)
        self.convLast1 = nn.Conv2d(128, 128, kernel_size=(1, 1), bias=False)
        self.convLast2 = nn.Conv2d(256, 256, kernel_size=(1, 1), bias=False)

    def _convs(self) -> list[nn.Conv2d]:
        head = [] if self.conv0 is None else [self.conv0]
        return [
            *head,
            self.conv1,
            self.conv1_add,
            self.conv2,
            self.conv3,
            self.conv4,
            self.conv5,
            self.conv6,
            self.conv7,
        ]

    def rows_used(self) -> int:
        """Input rows that reach the output: conv7 keeps only row 0 of conv6's two, so the last
        rows of the image (2 of 32) feed nothing; cropping them skips a quarter of the
        convolution work and changes no output."""
        rows = 1
        for conv in reversed(self._convs()):
            rows = (rows - 1) * conv.stride[0] + conv.kernel_size[0]
        return rows

    def forward(self, x: Tensor) -> Tensor:
        return self.tokens(self.columns(x))

    def columns(self, x: Tensor) -> Tensor:
        """The column convolutions: [B, 5, H, W] -> [B, 128, 1, W] (channels_last)."""
        x = x[:, :, : self.rows_used()].contiguous(memory_format=torch.channels_last)
        for conv in self._convs():
            x = x.to(conv.weight.dtype)
            if self.fused:
                x = torch.ops.mkldnn._convolution_pointwise(
                    x, conv.weight, None, [0, 0], list(conv.stride), [1, 1], 1, "relu", [], ""
                )
            else:
                x = F.relu(conv(x))
        return x

    def tokens(self, x: Tensor) -> Tensor:
        """The columns [B, 128, 1, W] as tokens through the encoder: [B, W, 256]."""
        # [B, 128, 1, W] in channels_last is [B, W, 128] in memory: a free view.
        tokens = x.squeeze(2).transpose(1, 2)
        a = _linear(tokens, self.convLast1.weight.flatten(1), None, True, self.fused)
        cat = torch.cat((a, self.transformer_encoder(a)), dim=-1)
        return _linear(cat, self.convLast2.weight.flatten(1), None, True, self.fused)


class CVTNet(nn.Module):
    """CVTNet: [B, 10, H, 900] range + BEV images -> [B, 768] = [g_ri, g_fused, g_bev]."""

    def __init__(self, input_height: int = 32, bev_head: BevHead = "released") -> None:
        super().__init__()
        if bev_head not in BEV_HEADS:
            raise ModelError(f"bev_head must be one of {BEV_HEADS}, not {bev_head!r}")
        self.bev_head: BevHead = bev_head
        self.input_height = input_height
        self.fused = False
        self.featureExtracter_RI = FeatureExtractor(5, input_height)
        self.featureExtracter_BEV = FeatureExtractor(5, input_height)
        # Unused by the released forward; kept so its checkpoints load strictly.
        self.convLast2 = nn.Conv2d(256, 256, kernel_size=(1, 1), bias=False)
        self.net_vlad = NetVLADLoupe(2 * D_MODEL, 2 * WIDTH, 64, 256)
        self.net_vlad_ri = NetVLADLoupe(D_MODEL, WIDTH, 64, 256)
        self.net_vlad_bev = NetVLADLoupe(D_MODEL, WIDTH, 64, 256)
        self.norm_1 = Norm(D_MODEL)
        self.norm_2 = Norm(D_MODEL)
        self.norm_3 = Norm(D_MODEL)
        self.norm_2_ext = Norm(D_MODEL)
        self.norm_3_ext = Norm(D_MODEL)
        self.attn1 = MultiHeadAttention(HEADS, D_MODEL)
        self.attn2 = MultiHeadAttention(HEADS, D_MODEL)
        self.ff1 = FeedForward(D_MODEL)
        self.ff2 = FeedForward(D_MODEL)
        self.attn1_ext = MultiHeadAttention(HEADS, D_MODEL)
        self.attn2_ext = MultiHeadAttention(HEADS, D_MODEL)
        self.ff1_ext = FeedForward(D_MODEL)
        self.ff2_ext = FeedForward(D_MODEL)

    def forward(self, x: Tensor) -> Tensor:
        """``x`` [B, 10, H, W] (RIV channels 0-4, BEV 5-9) -> [B, 768] fp32."""
        return self.head(*self.columns(x))

    def columns(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Both views' column convolutions, [B, 128, 1, W] each: the part that sees raw
        metres, which a runtime may keep in fp32 when it runs the rest in bf16."""
        return self.featureExtracter_RI.columns(x[:, 0:5]), self.featureExtracter_BEV.columns(
            x[:, 5:10]
        )

    def head(self, ri_columns: Tensor, bev_columns: Tensor) -> Tensor:
        """The rest of the network, from :meth:`columns` to the [B, 768] descriptor."""
        dtype = self.attn1.q_linear.weight.dtype
        ri = self.featureExtracter_RI.tokens(ri_columns)
        bev = self.featureExtracter_BEV.tokens(bev_columns)
        # The residual stream is fp32 whatever the weights' dtype; fp32 + bf16 promotes to fp32.
        ri = self.norm_1(F.normalize(ri.float(), dim=-1))
        bev = self.norm_1(F.normalize(bev.float(), dim=-1))
        ri_c, bev_c = ri.to(dtype), bev.to(dtype)  # no-ops in fp32
        b, n, d = ri.shape
        if self.fused:
            # NetVLAD's input [[fuse1, bev]; [fuse2, ri]] ([B, 2W, 512]) is written in place,
            # in the compute dtype, instead of three torch.cat copies.
            tokens = torch.empty((b, 2 * n, 2 * d), dtype=dtype, device=ri.device)
            tokens[:, :n, d:].copy_(bev)
            tokens[:, n:, d:].copy_(ri)

        fuse1 = self.norm_2(bev + self.attn1(bev_c, ri_c, ri_c))
        fuse1 = fuse1 + self.ff1(fuse1)
        fuse2 = self.norm_3(ri + self.attn2(ri_c, bev_c, bev_c))
        fuse2 = fuse2 + self.ff2(fuse2)
        # The second stage attends to the original (normed) views again.
        fuse1 = self.norm_2_ext(fuse1 + self.attn1_ext(fuse1, ri_c, ri_c))
        fuse2 = self.norm_3_ext(fuse2 + self.attn2_ext(fuse2, bev_c, bev_c))
        if self.fused:
            torch.add(fuse1, self.ff1_ext(fuse1), out=tokens[:, :n, :d])
            torch.add(fuse2, self.ff2_ext(fuse2), out=tokens[:, n:, :d])
            # The release L2-normalises every token first; NetVLAD folds that in as a scale.
            norms = torch.linalg.vector_norm(tokens, dim=-1, keepdim=True, dtype=torch.float32)
            pooled = self.net_vlad(tokens, norms.clamp_min(1e-12).reciprocal())
        else:
            fuse1 = fuse1 + self.ff1_ext(fuse1)
            fuse2 = fuse2 + self.ff2_ext(fuse2)
            stacked = torch.cat((torch.cat((fuse1, fuse2), dim=1), torch.cat((bev, ri), dim=1)), -1)
            pooled = self.net_vlad(F.normalize(stacked, dim=-1))
        g_fused = F.normalize(pooled, dim=1)
        if self.bev_head == "released":
            # The release sends both views through net_vlad_ri: one batched call here.
            both = F.normalize(self.net_vlad_ri(torch.cat((ri, bev), dim=0)), dim=1)
            g_ri, g_bev = both[:b], both[b:]
        else:
            g_ri = F.normalize(self.net_vlad_ri(ri), dim=1)
            g_bev = F.normalize(self.net_vlad_bev(bev), dim=1)
        return torch.cat((g_ri, g_fused, g_bev), dim=1)


#: Modules with a ``fused`` switch (oneDNN fused ops on, or plain exportable ops).
_FUSABLE = (
    Norm,
    MultiHeadAttention,
    FeedForward,
    _SelfAttention,
    _EncoderLayer,
    FeatureExtractor,
    CVTNet,
)

#: Modules whose parameters stay fp32 under bf16: small vectors used in fp32 arithmetic anyway.
_FP32_MODULES = (Norm, nn.LayerNorm, nn.BatchNorm1d)


def prepare_for_inference(
    model: CVTNet, dtype: torch.dtype = torch.float32, *, fused: bool = True
) -> CVTNet:
    """Eval mode, channels_last conv weights and, for bf16, bf16 matmul weights, in place.

    Under bf16 the column convolutions (conv0..conv7) stay fp32 as well: they see raw metres
    and their rounding is what NetVLAD amplifies most (cosine to fp32 0.99987 with them in bf16,
    0.99994 without, on the reference inputs). Norm, LayerNorm and BatchNorm parameters stay
    fp32. The weights are converted once here, not per call as ``torch.autocast`` would.
    ``fused`` turns on oneDNN's linear/conv + ReLU ops where this torch has them (they do not
    export to ONNX).
    """
    if dtype not in (torch.float32, torch.bfloat16):
        raise ModelError(f"unsupported compute dtype {dtype}")
    model.eval()
    use_fused = fused and _fusion_ops_available()
    keep: set[int] = set()
    for module in model.modules():
        if isinstance(module, _FUSABLE):
            module.fused = use_fused
        if isinstance(module, _FP32_MODULES):
            keep.add(id(module))
        if isinstance(module, FeatureExtractor):
            keep.update(id(conv) for conv in module._convs())
    for module in model.modules():
        target = torch.float32 if id(module) in keep else dtype
        for param in module.parameters(recurse=False):
            data = param.data.to(target)
            if data.dim() == 4:
                data = data.contiguous(memory_format=torch.channels_last)
            param.data = data
    return model


def compute_dtype(model: CVTNet) -> torch.dtype:
    """The dtype the model's matmuls run in (that of its attention weights)."""
    return model.attn1.q_linear.weight.dtype
