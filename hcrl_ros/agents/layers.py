"""Parameter-prediction building blocks (paper appendix F).

Given an input x and a condition embedding e = phi(g) (here the joint subtask embedding):

    PredictedConv2d:            y = K(e) * x + b          K(e) = Linear(e) reshaped to [out, in, k, k]
    FactorizedPredictedLinear:  y = W' diag(u(e)) W x + b  u(e) = Linear(e) in R^factors

Each sample in a batch carries its own condition, so each sample is convolved with its own kernel. A k x k
kernel is applied to the whole batch in one grouped convolution (the batch folded into the channel axis,
one group per sample); a 1x1 kernel with no padding, the case of the subtask controller's Conv1, is a
batched matrix product, which is faster.

Initialisation: the kernel generator is scaled so that, for an embedding whose entries have second moment
`embed_second_moment` (0.5 for ReLU(a * b) of independent unit normals, as the subtask embedding is at
initialisation), the predicted kernels start with He variance 2 / fan_in; the factor gate u(e) starts with
unit second moment. Both so that a freshly built network behaves like an ordinary He-initialised one.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class PredictedConv2d(nn.Module):
    """Convolution whose kernel is predicted per sample from a condition embedding, plus a learned bias.

    forward(x [B, in, H, W], embed [B, E]) -> [B, out, H', W'].
    """

    def __init__(self, embed_dim: int, in_channels: int, out_channels: int, kernel_size: int,
                 padding: int = 0, stride: int = 1, embed_second_moment: float = 0.5):
        super().__init__()
        self.embed_dim, self.in_channels, self.out_channels = embed_dim, in_channels, out_channels
        self.kernel_size, self.padding, self.stride = kernel_size, padding, stride
        fan_in = in_channels * kernel_size * kernel_size
        # generator: E -> out * in * k * k (one flattened kernel per sample)
        self.generator = nn.Linear(embed_dim, out_channels * fan_in)
        self.bias = nn.Parameter(torch.zeros(out_channels))
        nn.init.normal_(self.generator.weight, std=math.sqrt(2.0 / fan_in / (embed_dim * embed_second_moment)))
        nn.init.zeros_(self.generator.bias)

    def predict_weight(self, embed: torch.Tensor) -> torch.Tensor:
        """[B, E] -> [B, out, in, k, k]"""
        k = self.kernel_size
        return self.generator(embed).view(-1, self.out_channels, self.in_channels, k, k)

    def forward(self, x: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        if c != self.in_channels:
            raise ValueError(f"PredictedConv2d: expected {self.in_channels} input channels, got {c}")
        if embed.shape[0] != b:
            raise ValueError(f"PredictedConv2d: batch of {b} inputs but {embed.shape[0]} embeddings")
        weight = self.generator(embed)                                    # [B, out * in * k * k]
        if self.kernel_size == 1 and self.padding == 0 and self.stride == 1:
            # A 1x1 kernel is a batched matmul, faster than a grouped convolution.
            weight = weight.view(b, self.out_channels, c)                  # [B, out, in]
            bias = self.bias.to(weight.dtype)
            if x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
                # channels-last in and out: [B, H*W, in] @ [B, in, out] -> [B, H*W, out]
                xl = x.permute(0, 2, 3, 1).reshape(b, h * w, c).to(weight.dtype)
                y = torch.baddbmm(bias.view(1, 1, -1), xl, weight.transpose(1, 2))
                return y.view(b, h, w, self.out_channels).permute(0, 3, 1, 2)
            # [B, out, in] @ [B, in, H*W] -> [B, out, H*W]
            y = torch.baddbmm(bias.view(1, -1, 1), weight, x.reshape(b, c, h * w).to(weight.dtype))
            return y.view(b, self.out_channels, h, w)
        k = self.kernel_size
        # Fold the batch into channels: input [1, B*in, H, W], kernels [B*out, in, k, k], groups = B.
        y = F.conv2d(x.reshape(1, b * c, h, w), weight.view(b * self.out_channels, c, k, k),
                     padding=self.padding, stride=self.stride, groups=b)  # [1, B*out, H', W']
        y = y.view(b, self.out_channels, y.shape[-2], y.shape[-1])
        return y + self.bias.view(1, -1, 1, 1)

    def extra_repr(self) -> str:
        return (f"embed={self.embed_dim}, {self.in_channels}->{self.out_channels}, k={self.kernel_size}, "
                f"padding={self.padding}, stride={self.stride}")


class FactorizedPredictedLinear(nn.Module):
    """Fully-connected layer with a factorized weight gated by the condition: y = W' diag(u(e)) W x + b.

    W: in -> factors (no bias), u: E -> factors (linear), W': factors -> out (bias b).
    forward(x [B, in], embed [B, E]) -> [B, out].
    """

    def __init__(self, embed_dim: int, in_features: int, out_features: int, factors: int,
                 embed_second_moment: float = 0.5):
        super().__init__()
        self.embed_dim, self.in_features, self.out_features, self.factors = (
            embed_dim, in_features, out_features, factors)
        self.encode = nn.Linear(in_features, factors, bias=False)     # W  [factors, in]
        self.gate = nn.Linear(embed_dim, factors)                       # u(e) [B, factors]
        self.decode = nn.Linear(factors, out_features)                  # W' [out, factors], b [out]
        nn.init.kaiming_normal_(self.encode.weight, nonlinearity="linear")
        nn.init.normal_(self.gate.weight, std=math.sqrt(1.0 / (embed_dim * embed_second_moment)))
        nn.init.zeros_(self.gate.bias)
        nn.init.kaiming_normal_(self.decode.weight, nonlinearity="relu")
        nn.init.zeros_(self.decode.bias)

    def forward(self, x: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        # [B, in] -> [B, factors] * [B, factors] -> [B, out]
        return self.decode(self.encode(x) * self.gate(embed))

    def extra_repr(self) -> str:
        return f"embed={self.embed_dim}, {self.in_features}->{self.factors}->{self.out_features}"
