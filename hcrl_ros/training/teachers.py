"""The paper's route to a distillation teacher (appendix F): one actor-critic teacher per seen subtask.

Each of the 30 seen subtasks gets its own teacher network (Conv1(32x3x3-1)-Pool(2)-Conv2(64x3x3-1)-FC1(256),
action and baseline heads), trained with actor-critic and GAE on the world's reward (RMSProp at the paper's
1e-3 for teachers, entropy 0.01 decayed to 0). All 30 train in one batched loop: every row of the batched
world runs an episode of a random seen subtask, and `TeacherBank` routes each row to its subtask's network,
so a teacher only ever sees its own subtask. The bank then replaces the subtask expert in distillation:
`hcrl train-subtask --teacher runs/teachers/best.pt`.

Teachers exist only for seen subtasks, so the checkpoint kept as `best.pt` is picked by success on seen
subtasks (fixed-seed episodes), not on the validation subtasks that pick the student.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.config import SubtaskTrainingConfig, TeacherConfig
from hcrl_ros.agents.placement import device_of
from hcrl_ros.agents.subtask_controller import TeacherBank
from hcrl_ros.training.optim import actor_critic_terms, update
from hcrl_ros.training.run_loop import RecentEpisodes, RunLoop, start_run
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import TeacherRunOptions
from hcrl_ros.training.subtask import SubtaskRollout, subtask_world
from hcrl_ros.world.tasks import SEEN_SUBTASKS


def train_teachers(train_cfg: SubtaskTrainingConfig = SubtaskTrainingConfig(),
                   options: TeacherRunOptions = TeacherRunOptions()) -> Path:
    """Run (or resume) actor-critic for the bank of teachers; returns the path of the best checkpoint."""
    out = start_run(options)
    bank = TeacherBank(TeacherConfig(), options.subtasks or SEEN_SUBTASKS).to(options.device)
    subtasks = [list(s) for s in bank.subtasks]
    run = RunLoop(options, out, options.iterations)
    optimizer = run.resume(bank, lambda _: torch.optim.RMSprop(
        bank.parameters(), lr=train_cfg.lr_teacher, alpha=train_cfg.rmsprop_alpha, eps=train_cfg.rmsprop_eps))
    if run.resumed and run.resumed.get("subtasks") != subtasks:
        raise ValueError(f"{run.latest} holds teachers for other subtasks ({run.resumed.get('subtasks')}) than "
                         "asked for")
    (out / "run.json").write_text(json.dumps({"train_config": train_cfg.to_dict(), "options": asdict(options)},
                                             indent=2))
    generator = torch.Generator().manual_seed(options.seed * 1000 + run.iteration)
    world = subtask_world(train_cfg, options.num_envs, seed=options.seed * 1000 + run.iteration,
                          subtasks=bank.subtasks)
    rollout = SubtaskRollout(world, bank, generator, options.precision)
    recent = RecentEpisodes(1000)

    def evaluate(iteration):
        res = evaluate_teachers(bank, options.eval_episodes)
        print(f"  its subtasks: success {res['success']:.3f} reward {res['reward']:.3f} "
              f"(worst subtask {res['worst_success']:.3f})", flush=True)
        run.log({f"eval/{k}": res[k] for k in ("success", "reward", "worst_success")})
        return res["success"], {"eval": res}

    for iteration in run.iterations(evaluate, {"subtasks": subtasks, "precision": options.precision}):
        batch, _ = rollout.collect(options.rollout_steps, with_teacher=False)
        T, B = batch["action"].shape
        flat = lambda x: x.reshape(T * B, *x.shape[2:])  # noqa: E731  [T, B, ...] -> [T*B, ...]
        with autocast(options.precision):
            out_ = bank((flat(batch["prev"]), flat(batch["obs"])), flat(batch["verb"]), flat(batch["target"]))
        logp_all = torch.log_softmax(out_.logits.float(), -1)                   # [T*B, 13]
        policy_loss, value_loss, entropy = actor_critic_terms(logp_all, out_.value.float(), batch, train_cfg)
        update(bank, optimizer, policy_loss + value_loss - train_cfg.entropy_at(iteration) * entropy)
        recent.take(rollout)
        run.iteration_done(T * B, lambda: (
            f"[teachers] it {run.iteration}/{run.total} env_steps {run.samples} policy {policy_loss.item():.3f} "
            f"value {value_loss.item():.3f} entropy {entropy.item():.2f} train_success {recent.success:.3f} "
            f"return {recent.mean_return:.2f}",
            {"loss/policy": policy_loss.item(), "loss/value": value_loss.item(), "train/entropy": entropy.item(),
             "train/success": recent.success, "train/return": recent.mean_return}))
    return out / "best.pt"


@torch.no_grad()
def evaluate_teachers(bank: TeacherBank, episodes: int = 600, seed: int = 777, map_sizes=(10,),
                      train_cfg: SubtaskTrainingConfig = SubtaskTrainingConfig()) -> dict:
    """One episode per row on the bank's subtasks (actions sampled): mean reward, success, and the success
    of the worst subtask."""
    world = subtask_world(train_cfg, episodes, seed, subtasks=bank.subtasks, map_sizes=map_sizes)
    generator = torch.Generator().manual_seed(seed)
    obs = world.reset().copy()
    prev = obs.copy()
    subtask = np.stack(world.current_subtask(), 1)              # [episodes, 2] (verb, object)
    reward = np.full(episodes, math.nan)
    success = np.zeros(episodes, dtype=bool)
    device = device_of(bank)
    while np.isnan(reward).any():
        verb, target = (torch.as_tensor(x) for x in world.current_subtask())
        logits = bank((torch.from_numpy(prev).to(device), torch.from_numpy(obs).to(device)), verb,
                      target).logits.float().cpu()
        action = torch.multinomial(F.softmax(logits, -1), 1, generator=generator).squeeze(1).numpy()
        next_obs, _, done, info = world.step(action)
        first = done & np.isnan(reward)
        reward[first] = info.episode_return[first]
        success[first] = info.success[first]
        prev = np.where(done[:, None, None, None], next_obs, obs)
        obs = next_obs.copy()
    per_subtask = [success[(subtask == s).all(1)].mean() for s in np.unique(subtask, axis=0)]
    return {"episodes": episodes, "reward": float(reward.mean()), "success": float(success.mean()),
            "worst_success": float(min(per_subtask))}
