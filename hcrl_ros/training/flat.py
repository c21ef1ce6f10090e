"""Training the flat baseline (paper section 6.1, appendix F), top to bottom.

The flat controller has the meta controller's inputs and instruction memory but picks primitive actions
itself. The hyperparameters are the meta controller's (`MetaTrainingConfig`: appendix F gives the flat
controller no others). Three phases, all on batches of episodes, one env step per decision:

1. Pre-training on single seen instructions (the paper's: the memory holds one instruction, so r_t is fixed
   throughout the episode).
2. Fine-tuning with the instruction memory on lists of 1-4 seen instructions.
   Both in `FlatRunOptions.imitation_world`: the original world by default, as the meta controller's
   imitation and the shipped flat_controller.pt (the paper's curriculum: the forgiving one).
3. Actor-critic with GAE on the original world, lists of 4.

Phases 1 and 2 are imitation (ours, to fit a 2-core machine, as the meta controller's warm start; the paper
uses actor-critic throughout): DAgger towards the Near-Optimal expert's primitive actions (its uniform
distribution over optimal actions for the subtask it would pursue) and towards the pointer shift that
brings the flat controller's pointer to the world's current instruction. The flat controller must tell
from the observations alone when an instruction is done; the hierarchical agent gets that from beta.
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.flat_controller import FlatAgent, FlatController, FlatControllerConfig
from hcrl_ros.protocol import shift_towards
from hcrl_ros.training.meta import MetaTrainingConfig, instruction_world, teacher_share
from hcrl_ros.training.optim import normalized_gae, update
from hcrl_ros.training.run_loop import RecentEpisodes, RunLoop, start_run
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import FlatRunOptions
from hcrl_ros.world.experts import near_optimal_subtasks, subtask_expert


def expert_labels(world, pointer: torch.Tensor):
    """What the Near-Optimal expert would do at the world's current state: (action distribution [B, 13],
    the shift index [B] that moves `pointer` [B, L] towards the world's current instruction)."""
    verb, target = near_optimal_subtasks(world)
    optimal = torch.from_numpy(subtask_expert(world.obs, verb, target)[1]).float()
    shift_index = shift_towards(pointer.argmax(1).cpu().numpy(), world.current_instruction) + 1   # into SHIFTS
    return optimal / optimal.sum(1, keepdim=True), torch.from_numpy(shift_index)


def train_flat(cfg: MetaTrainingConfig = MetaTrainingConfig(), options: FlatRunOptions = FlatRunOptions()) -> Path:
    """Run (or resume) the three phases; returns the best checkpoint's path (by success on 4-instruction
    train lists in the original world)."""
    out = start_run(options)
    if options.init_checkpoint:  # its own trunk shape (older files: ReLU Conv1), not the trunk options
        model = FlatController.load(options.init_checkpoint).float()
    else:
        model = FlatController(FlatControllerConfig(pool_stride=options.pool_stride,
                                                    conv1_activation=options.conv1_activation))
    model.to(options.device)

    def lr_at(iteration):
        return cfg.lr_finetune if options.phase(iteration) == "actor_critic" else (options.lr or cfg.lr_imitation)

    run = RunLoop(options, out, options.total)
    # One RMSprop throughout, its learning rate changed at the switch to actor-critic (a fresh one's first
    # steps are ~6x the learning rate on every parameter: see training/meta.py).
    optimizer = run.resume(model, lambda _: torch.optim.RMSprop(model.parameters(), lr=lr_at(0),
                                                                alpha=cfg.rmsprop_alpha, eps=cfg.rmsprop_eps))
    (out / "run.json").write_text(json.dumps({"train_config": cfg.to_dict(), "options": asdict(options)}, indent=2))

    def start_phase(phase, it):
        lengths = {"pretrain": (1,), "imitation": cfg.curriculum_lengths, "actor_critic": (cfg.finetune_length,)}[phase]
        forgiving = phase != "actor_critic" and options.imitation_world == "forgiving"
        world = instruction_world(cfg, options.num_envs, options.seed * 7919 + it, forgiving=forgiving, lengths=lengths,
                                  max_objects_per_type=options.max_objects_per_type)
        world.reset()
        return FlatAgent(model, world, greedy=False, seed=options.seed + it)

    phase = options.phase(run.iteration)
    agent = start_phase(phase, run.iteration)
    rng = np.random.default_rng(options.seed + run.iteration)
    recent = RecentEpisodes(500)

    def evaluate(iteration):
        res = evaluate_flat(model, "train", options.eval_episodes, seed=4242)
        print(f"  train split (4 instructions, original world): reward {res['reward']:.2f} "
              f"success {res['success']:.3f}", flush=True)
        run.log({"eval/train_success": res["success"], "eval/train_reward": res["reward"]})
        return res["success"], {"eval": res}

    for iteration in run.iterations(evaluate, {"precision": options.precision}):
        if options.phase(iteration) != phase:
            phase = options.phase(iteration)
            optimizer.param_groups[0]["lr"] = lr_at(iteration)
            agent = start_phase(phase, iteration)
        imitating = phase != "actor_critic"
        share = (teacher_share(iteration, cfg.teacher_drive_iterations, options.teacher_share_floor)
                 if imitating else 0.0)
        teacher_rows = torch.from_numpy(rng.random(options.num_envs) < share).to(options.device)
        steps = _rollout(model, agent, teacher_rows, imitating, options, recent)
        warming = iteration - options.pretrain_iterations - options.imitation_iterations < cfg.value_warmup_iterations
        policy_loss, loss = _losses(model, agent, steps, imitating, warming, options, cfg)
        update(model, optimizer, loss)
        run.iteration_done(len(steps) * options.num_envs, lambda: (
            f"[{phase}] it {run.iteration}/{run.total} env_steps {run.samples} loss {policy_loss.item():.3f} "
            f"train_success {recent.success:.3f} return {recent.mean_return:.2f}",
            {"loss/policy": policy_loss.item(), "train/success": recent.success, "train/return": recent.mean_return}))
    return out / "best.pt"


def _rollout(model: FlatController, agent: FlatAgent, teacher_rows: torch.Tensor, imitating: bool,
             options: FlatRunOptions, recent: RecentEpisodes) -> list[dict]:
    """`options.rollout_steps` steps of every row, the expert acting on `teacher_rows`; each step's inputs,
    decisions, reward and (imitating) the expert's labels, on the model's device. Finished episodes go to
    `recent`."""
    world, device = agent.world, agent.memory.device
    steps = []
    model.eval()
    for _ in range(options.rollout_steps):
        obs = world.obs
        step = {"prev": torch.from_numpy(agent.prev_obs).to(device), "obs": torch.from_numpy(obs.copy()).to(device),
                "state": agent.state, "instructions": (world.instructions.copy(), world.num_instructions.copy())}
        if imitating:
            step["teacher_actions"], step["teacher_shift"] = (
                label.to(device) for label in expert_labels(world, agent.state.pointer))
        with torch.no_grad(), autocast(options.precision):
            out, shift_index, action, nxt = model.decide((step["prev"], step["obs"]), agent.state, agent.memory,
                                                   agent.mask, generator=agent.generator)
            if teacher_rows.any():
                forced = model.decide((step["prev"], step["obs"]), agent.state, agent.memory, agent.mask,
                                      generator=agent.generator, forced_shift=step["teacher_shift"])[3]
                expert_action = step["teacher_actions"].argmax(1)
                action = torch.where(teacher_rows, expert_action, action)
                shift_index = torch.where(teacher_rows, step["teacher_shift"], shift_index)
                nxt = type(nxt)(*(torch.where(teacher_rows[:, None], f, x) for f, x in zip(forced, nxt)))
        agent.state = nxt
        agent.prev_obs = obs.copy()
        _, reward, done, info = world.step(action.cpu().numpy())
        if done.any():
            rows = np.flatnonzero(done)
            agent.reset(rows)
            recent.add(zip(info.episode_return[rows].tolist(), info.success[rows].tolist()))
        step.update(action=action, shift_index=shift_index, reward=torch.from_numpy(reward).to(device),
                    done=torch.from_numpy(done).to(device), value=out.value.float())
        steps.append(step)
    model.train()
    return steps


def _losses(model: FlatController, agent: FlatAgent, steps: list[dict], imitating: bool, warming: bool,
            options: FlatRunOptions, cfg: MetaTrainingConfig):
    """The learning forward over all T*B states of a rollout: (the policy's loss, the loss to minimise).
    Imitating: the expert's actions and shifts; else actor-critic with GAE (the baseline alone while
    `warming`)."""
    cat = lambda key: torch.cat([s[key] for s in steps])  # noqa: E731  [T*B, ...]
    state = type(steps[0]["state"])(*(torch.cat([s["state"][i] for s in steps]) for i in range(2)))
    memory, mask = model.encode_instructions(np.concatenate([s["instructions"][0] for s in steps]),
                                             np.concatenate([s["instructions"][1] for s in steps]))
    shift_index = cat("teacher_shift") if imitating else cat("shift_index")
    with autocast(options.precision):
        out = model((cat("prev"), cat("obs")), state, memory, mask, shift_index=shift_index)
    logp = torch.log_softmax(out.action_logits.float(), -1)                     # [T*B, 13]
    if imitating:
        loss = -(cat("teacher_actions") * logp).sum(1).mean() + F.cross_entropy(out.shift_logits, shift_index)
        return loss, loss
    reward, done = torch.stack([s["reward"] for s in steps]), torch.stack([s["done"] for s in steps])
    values = torch.stack([s["value"] for s in steps])
    with torch.no_grad(), autocast(options.precision):
        h, shift_logits = model.context((torch.from_numpy(agent.prev_obs), torch.from_numpy(agent.world.obs)),
                                        agent.state)
        last = model.read_and_act(h, agent.state, shift_logits.argmax(-1), agent.memory, agent.mask)[3]
    adv, returns = normalized_gae(reward, values, done, last.float(), cfg.gamma, cfg.gae_lambda)
    logp_taken = (logp.gather(1, cat("action")[:, None]).squeeze(1)
                  - F.cross_entropy(out.shift_logits, shift_index, reduction="none"))
    entropy = -(logp.exp() * logp).sum(1).mean()
    policy_loss = -(logp_taken * adv).mean()
    value_loss = 0.5 * (out.value.float() - returns).pow(2).mean()
    return policy_loss, value_loss if warming else policy_loss + value_loss - cfg.entropy_weight * entropy


def evaluate_flat(model: FlatController, split="train", episodes=500, seed=0, forgiving=False, greedy=True):
    from hcrl_ros.training.evaluation import quick_check
    return quick_check(lambda world, seed_, checkpoint=None: FlatAgent(model, world, greedy=greedy, seed=seed_),
                       split, episodes, seed, forgiving)


def build_flat_agent(world, seed, checkpoint, greedy: bool = True, device: str = "cpu"):
    """`hcrl eval --agent flat --checkpoint FLAT.pt` (on `device`)."""
    return FlatAgent(FlatController.load(checkpoint, map_location=device), world, greedy=greedy, seed=seed)
