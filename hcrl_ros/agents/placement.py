"""Networks on any device, their random draws from CPU generators.

The controllers' seeded torch.Generators are CPU ones (one stream per agent or rollout, as the evaluation
protocol and the trainers seed them), and a CPU generator cannot draw for a CUDA tensor. So every draw is made
on the CPU and its result put beside the tensor it was drawn for: on the CPU both moves are no-ops and the
draws are what they always were; on a GPU, a draw of a whole batch is one transfer each way.
"""
from __future__ import annotations

import itertools

import torch
from torch import nn


def device_of(module: nn.Module) -> torch.device:
    """Where a network's weights are, and so where its inputs go (the CPU for a module without any, such as a
    scripted stand-in)."""
    for tensor in itertools.chain(module.parameters(), module.buffers()):
        return tensor.device
    return torch.device("cpu")


def draw(probs: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """One category per row of `probs` [B, K] (long [B], on probs' device), drawn from `generator`."""
    return torch.multinomial(probs.cpu(), 1, generator=generator).squeeze(1).to(probs.device)


def draw_uniform(count: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """`count` draws of U[0, 1) from `generator`, on `device`."""
    return torch.rand(count, generator=generator).to(device)
