"""What every trainer's update shares: the actor-critic terms (GAE, A2C's losses) and the update step (add the
analogy regularizer, back-propagate, clip, step). The run around it is training/run_loop.py."""
from __future__ import annotations

import torch

GRAD_CLIP_NORM = 40.0  # ours (the paper gives none): a bound for rare spikes, far above typical norms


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


def gae(reward, value, done, last_value, gamma: float, lam: float):
    """Generalized advantage estimation over [T, B] tensors; `done` cuts the bootstrap at episode ends."""
    T = reward.shape[0]
    adv = torch.zeros_like(reward)
    running = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(T)):
        alive = 1.0 - done[t].float()
        delta = reward[t] + gamma * next_value * alive - value[t]
        running = delta + gamma * lam * alive * running
        adv[t] = running
        next_value = value[t]
    return adv, adv + value


def normalized_gae(reward, value, done, last_value, gamma: float, lam: float):
    """`gae`, flattened to [T*B]: (advantages normalised to mean 0 and std 1, returns)."""
    adv, returns = gae(reward, value, done, last_value, gamma, lam)
    adv, returns = adv.reshape(-1), returns.reshape(-1)
    return (adv - adv.mean()) / (adv.std() + 1e-8), returns


def actor_critic_terms(logp_all, value, batch, train_cfg):
    """A2C with GAE on a rollout batch ([T, B] tensors from `SubtaskRollout.collect`), from the network's
    log-probabilities [T*B, 13] and values [T*B] on its states, with `train_cfg`'s gamma and gae_lambda
    (a SubtaskTrainingConfig): (policy-gradient loss with normalised advantages, value loss, entropy)."""
    adv, returns = normalized_gae(batch["reward"], batch["value"], batch["done"], batch["last_value"],
                                  train_cfg.gamma, train_cfg.gae_lambda)
    value_loss = 0.5 * (value - returns).pow(2).mean()
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    policy_loss = -(logp_all.gather(1, batch["action"].reshape(-1, 1)).squeeze(1) * adv).mean()
    return policy_loss, value_loss, entropy
