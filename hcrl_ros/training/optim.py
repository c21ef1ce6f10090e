"""What every trainer shares: the update step (add the analogy regularizer, back-propagate, clip, step) and
resuming a run from its latest.pt."""
from __future__ import annotations

import math

import torch

from hcrl_ros.agents.checkpoint import load_checkpoint

GRAD_CLIP_NORM = 40.0  # ours (the paper gives none): a bound for rare spikes, far above typical norms


def bf16_autocast(enabled: bool):
    """bfloat16 autocast on the CPU (about 2x faster for these networks here), or nothing when disabled."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled)


def update(model: torch.nn.Module, optimizer: torch.optim.Optimizer, loss: torch.Tensor, regularizer=None,
           embed_fns=None) -> dict:
    """One optimizer step on `loss` (+ xi * L_AM on each of `embed_fns`, default `model.embed`, when a
    regularizer is given); returns the regularizer's detached terms, summed over the embeddings ({} without
    one)."""
    terms = {}
    if regularizer is not None:
        for embed in embed_fns or (model.embed,):
            am, these = regularizer.loss(embed)
            loss = loss + am
            terms = {k: terms.get(k, 0.0) + v for k, v in these.items()}
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP_NORM)
    optimizer.step()
    return terms


def resume(latest, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> tuple[int, float, int, dict]:
    """Load a run's resumable checkpoint `latest` (if it exists) into `model` and `optimizer`. Returns
    (iteration, best score, environment steps, the checkpoint's other entries): (0, -inf, 0, {}) for a
    fresh run."""
    if not latest.exists():
        return 0, -math.inf, 0, {}
    ckpt = load_checkpoint(latest, model.checkpoint_kind)
    ckpt.load_into(model)
    optimizer.load_state_dict(ckpt.extra["optimizer"])
    print(f"resumed {latest} at iteration {ckpt.extra['iteration']}", flush=True)
    return (int(ckpt.extra["iteration"]), float(ckpt.extra["best_score"]), int(ckpt.extra["env_steps"]),
            ckpt.extra)
