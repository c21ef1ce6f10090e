"""The update step every trainer shares: add the analogy regularizer, back-propagate, clip, step."""
from __future__ import annotations

import torch

GRAD_CLIP_NORM = 40.0  # ours (the paper gives none): a bound for rare spikes, far above typical norms


def update(model: torch.nn.Module, optimizer: torch.optim.Optimizer, loss: torch.Tensor, regularizer=None) -> dict:
    """One optimizer step on `loss` (+ xi * L_AM on `model.embed` when a regularizer is given); returns the
    regularizer's detached terms ({} without one)."""
    terms = {}
    if regularizer is not None:
        am, terms = regularizer.loss(model.embed)
        loss = loss + am
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP_NORM)
    optimizer.step()
    return terms
