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

from hcrl_ros.agents.checkpoint import save_checkpoint
from hcrl_ros.agents.flat_controller import FlatAgent, FlatController, FlatControllerConfig
from hcrl_ros.protocol import shift_towards
from hcrl_ros.training.meta import MetaTrainingConfig, instruction_world, teacher_share
from hcrl_ros.training.optim import (
    RecentEpisodes, RunClock, log_scalars, normalized_gae, open_writer, resume, start_run, update
)
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import FlatRunOptions
from hcrl_ros.world.experts import near_optimal_subtasks, subtask_expert


def expert_labels(world, pointer: torch.Tensor):
    """What the Near-Optimal expert would do at the world's current state: (action distribution [B, 13],
    the shift index [B] that moves `pointer` [B, L] towards the world's current instruction)."""
    verb, target = near_optimal_subtasks(world)
    optimal = torch.from_numpy(subtask_expert(world.obs, verb, target)[1]).float()
    shift = shift_towards(pointer.argmax(1).numpy(), world.current_instruction) + 1   # index into SHIFTS
    return optimal / optimal.sum(1, keepdim=True), torch.from_numpy(shift)


def train_flat(cfg: MetaTrainingConfig = MetaTrainingConfig(), options: FlatRunOptions = FlatRunOptions()) -> Path:
    """Run (or resume) the three phases; returns the best checkpoint's path (by success on 4-instruction
    train lists in the original world)."""
    out = start_run(options)
    if options.init_checkpoint:  # its own trunk shape (older files: ReLU Conv1), not the trunk options
        model = FlatController.load(options.init_checkpoint).float()
        model_cfg = model.config
    else:
        model_cfg = FlatControllerConfig(pool_stride=options.pool_stride, conv1_activation=options.conv1_activation)
        model = FlatController(model_cfg)

    def lr_at(iteration):
        return cfg.lr_finetune if options.phase(iteration) == "actor_critic" else (options.lr or cfg.lr_imitation)

    # One RMSprop throughout, its learning rate changed at the switch to actor-critic (a fresh one's first
    # steps are ~6x the learning rate on every parameter: see training/meta.py).
    optimizer = torch.optim.RMSprop(model.parameters(), lr=lr_at(0), alpha=cfg.rmsprop_alpha, eps=cfg.rmsprop_eps)
    latest = out / "latest.pt"
    iteration, best_score, env_steps, _ = resume(latest, model, optimizer)
    (out / "run.json").write_text(json.dumps({"train_config": cfg.to_dict(), "options": asdict(options)}, indent=2))
    writer = open_writer(options, out)

    def start_phase(phase, it):
        lengths = {"pretrain": (1,), "imitation": cfg.curriculum_lengths, "actor_critic": (cfg.finetune_length,)}[phase]
        forgiving = phase != "actor_critic" and options.imitation_world == "forgiving"
        world = instruction_world(cfg, options.num_envs, options.seed * 7919 + it, forgiving=forgiving, lengths=lengths,
                                  max_objects_per_type=options.max_objects_per_type)
        world.reset()
        return FlatAgent(model, world, greedy=False, seed=options.seed + it)

    phase = options.phase(iteration)
    agent = start_phase(phase, iteration)
    rng = np.random.default_rng(options.seed + iteration)
    clock = RunClock()
    recent = RecentEpisodes(500)
    while iteration < options.total:
        if options.phase(iteration) != phase:
            phase = options.phase(iteration)
            optimizer.param_groups[0]["lr"] = lr_at(iteration)
            agent = start_phase(phase, iteration)
        imitating = phase != "actor_critic"
        world = agent.world
        share = (teacher_share(iteration, cfg.teacher_drive_iterations, options.teacher_share_floor)
                 if imitating else 0.0)
        teacher_rows = torch.from_numpy(rng.random(options.num_envs) < share)

        # ---- rollout: T steps of B rows
        steps = []
        model.eval()
        for _ in range(options.rollout_steps):
            obs = world.obs
            step = {"prev": torch.from_numpy(agent.prev_obs), "obs": torch.from_numpy(obs.copy()),
                    "state": agent.state, "instructions": (world.instructions.copy(), world.num_instructions.copy())}
            if imitating:
                step["teacher_actions"], step["teacher_shift"] = expert_labels(world, agent.state.pointer)
            with torch.no_grad(), autocast(options.precision):
                out_, shift, action, nxt = model.decide((step["prev"], step["obs"]), agent.state, agent.memory,
                                                        agent.mask, generator=agent.generator)
                if teacher_rows.any():
                    forced = model.decide((step["prev"], step["obs"]), agent.state, agent.memory, agent.mask,
                                          generator=agent.generator, forced_shift=step["teacher_shift"])[3]
                    expert_action = step["teacher_actions"].argmax(1)
                    action = torch.where(teacher_rows, expert_action, action)
                    shift = torch.where(teacher_rows, step["teacher_shift"], shift)
                    nxt = type(nxt)(*(torch.where(teacher_rows[:, None], f, x) for f, x in zip(forced, nxt)))
            agent.state = nxt
            agent.prev_obs = obs.copy()
            _, reward, done, info = world.step(action.numpy())
            if done.any():
                rows = np.flatnonzero(done)
                agent.reset(rows)
                recent.add(zip(info.episode_return[rows].tolist(), info.success[rows].tolist()))
            step.update(action=action, shift=shift, reward=torch.from_numpy(reward), done=torch.from_numpy(done),
                        value=out_.value.float())
            steps.append(step)
        model.train()
        T, B = len(steps), options.num_envs
        env_steps += T * B

        # ---- learning forward over all T*B states
        cat = lambda key: torch.cat([s[key] for s in steps])  # noqa: E731  [T*B, ...]
        state = type(steps[0]["state"])(*(torch.cat([s["state"][i] for s in steps]) for i in range(2)))
        memory, mask = model.encode_instructions(np.concatenate([s["instructions"][0] for s in steps]),
                                                 np.concatenate([s["instructions"][1] for s in steps]))
        shift = cat("teacher_shift") if imitating else cat("shift")
        with autocast(options.precision):
            out_ = model((cat("prev"), cat("obs")), state, memory, mask, shift=shift)
        logp = torch.log_softmax(out_.action_logits.float(), -1)                     # [T*B, 13]
        if imitating:
            action_loss = -(cat("teacher_actions") * logp).sum(1).mean()
            shift_loss = F.cross_entropy(out_.shift_logits, shift)
            policy_loss = loss = action_loss + shift_loss
        else:
            reward, done = torch.stack([s["reward"] for s in steps]), torch.stack([s["done"] for s in steps])
            values = torch.stack([s["value"] for s in steps])
            with torch.no_grad(), autocast(options.precision):
                h, shift_logits = model.context((torch.from_numpy(agent.prev_obs), torch.from_numpy(world.obs)),
                                                agent.state)
                last = model.read_and_act(h, agent.state, shift_logits.argmax(-1), agent.memory, agent.mask)[3]
            adv, returns = normalized_gae(reward, values, done, last.float(), cfg.gamma, cfg.gae_lambda)
            logp_taken = (logp.gather(1, cat("action")[:, None]).squeeze(1)
                          - F.cross_entropy(out_.shift_logits, shift, reduction="none"))
            entropy = -(logp.exp() * logp).sum(1).mean()
            policy_loss = -(logp_taken * adv).mean()
            value_loss = 0.5 * (out_.value.float() - returns).pow(2).mean()
            warming = iteration - options.pretrain_iterations - options.imitation_iterations < cfg.value_warmup_iterations
            loss = value_loss if warming else policy_loss + value_loss - cfg.entropy_weight * entropy
        update(model, optimizer, loss)
        iteration += 1
        clock.iteration_done(T * B)

        if iteration % 10 == 0 and options.log:
            rate = clock.samples_per_s()
            succ, ret = recent.success, recent.mean_return
            print(f"[{phase}] it {iteration}/{options.total} env_steps {env_steps} loss {policy_loss.item():.3f} "
                  f"train_success {succ:.3f} return {ret:.2f} {rate:.0f} steps/s", flush=True)
            log_scalars(writer, iteration, {"loss/policy": policy_loss.item(), "train/success": succ,
                                            "train/return": ret})
        if iteration % options.eval_every == 0 or iteration == options.total:
            with clock.evaluation():
                res = evaluate_flat(model, "train", options.eval_episodes, seed=4242)
            print(f"  train split (4 instructions, original world): reward {res['reward']:.2f} "
                  f"success {res['success']:.3f}", flush=True)
            log_scalars(writer, iteration, {"eval/train_success": res["success"], "eval/train_reward": res["reward"]})
            if res["success"] > best_score:
                best_score = res["success"]
                save_checkpoint(out / "best.pt", model, model_cfg, {
                    "iteration": iteration, "eval": res, "env_steps": env_steps, "precision": options.precision})
        if iteration % options.checkpoint_every == 0 or iteration == options.total:
            save_checkpoint(latest, model, model_cfg, {
                "iteration": iteration, "best_score": best_score, "env_steps": env_steps,
                "precision": options.precision, "optimizer": optimizer.state_dict()})
    if writer:
        writer.close()
    clock.write(out)
    return out / "best.pt"


def evaluate_flat(model: FlatController, split="train", episodes=500, seed=0, forgiving=False, greedy=True):
    from hcrl_ros.training.evaluation import quick_check
    return quick_check(lambda world, seed_, checkpoint=None: FlatAgent(model, world, greedy=greedy, seed=seed_),
                       split, episodes, seed, forgiving)


def build_flat_agent(world, seed, checkpoint, greedy: bool = True):
    """`hcrl eval --agent flat --checkpoint FLAT.pt`."""
    return FlatAgent(FlatController.load(checkpoint), world, greedy=greedy, seed=seed)
