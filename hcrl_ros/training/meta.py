"""Training the meta controller on top of a frozen subtask controller (paper section 5.3, appendices E.2, F).

Two phases, both on batches of instruction-list episodes, one env step per meta step:

1. Imitation warm start (ours, to fit the compute of a 2-core machine; the paper trains from reward only for
   150K iterations x 512 episodes). DAgger: the meta controller drives (after a short hand-over from the
   teacher) and, at every state it reaches, is pulled towards the decisions of the scripted Near-Optimal
   meta controller: the subtask it would send, the update decision (update when that subtask differs from
   the one running, or the pointer must move), and the pointer shift that brings the meta controller's own
   pointer to the world's current instruction (the soft scheme's labels are the teacher's own, with a loss on
   its blended pointer: docs/experiments.md §5). Map sizes 7-10 and lists of 1-4 instructions (appendix F's
   curriculum, every length from the start), on the original world (object density [0, 0.3]; no cap on a
   type's copies by default: `MetaRunOptions.max_objects_per_type`).
2. Actor-critic with GAE on the original world (Eq. 11): for the hard scheme the policy gradient of the
   subtask arguments and the shift counts only where the meta controller updated, plus the gradient of the
   update decision itself and the update penalty eta * sigma(phi_update); the soft scheme's subtask arguments;
   the analogy regularizer on the meta controller's subtask embedding throughout (reused from the subtask
   controller's, not copied). One RMSprop across both phases, a small learning rate, the baseline fitted
   alone first, 256 rows x 8 steps per update: what kept the imitated policy from collapsing
   (docs/experiments.md). Keep `best.pt` (greedy success, or reward, on `MetaRunOptions.select_split`).

The instruction lists come from the seen instructions only (the `train` split); Test #2/#4 stay unseen.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.analogy import AnalogyRegularizer
from hcrl_ros.agents.checkpoint import load_checkpoint
from hcrl_ros.agents.config import AnalogyConfig, _DictMixin
from hcrl_ros.agents.hierarchical import HierarchicalAgent, ScriptedMetaAgent, hierarchical_step
from hcrl_ros.agents.meta_controller import MetaController, MetaControllerConfig, MetaDecision, MetaOutput, MetaState
from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.protocol import shift_towards
from hcrl_ros.training.optim import normalized_gae, update
from hcrl_ros.training.run_loop import RecentEpisodes, RunLoop, start_run
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import MetaRunOptions
from hcrl_ros.world.experts import near_optimal_subtasks
from hcrl_ros.world.tasks import get_split
from hcrl_ros.world.world import BatchedWorld, WorldConfig


@dataclass(frozen=True)
class MetaTrainingConfig(_DictMixin):
    """Meta controller hyperparameters, also the flat baseline's: appendix F's (marked paper) and ours. The
    subtask controller's are `SubtaskTrainingConfig` in hcrl_ros/agents/config.py; how a run is carried out
    (iterations, rows, cadence, worlds' cap) is `MetaRunOptions` / `FlatRunOptions` (training/run_options.py).
    Four of the paper's are kept as its record only (marked "unused"): the imitation warm start replaces its
    reward-only curriculum, and the run options set the iterations and rows."""
    episodes_per_iteration: int = 512        # 16 threads x 32 episodes (paper; unused: MetaRunOptions' rows)
    lr_curriculum: float = 2.5e-4            # soft architecture, curriculum (paper; unused)
    # Actor-critic after imitation (ours): the paper's 1e-4 wrecked the imitated policy (81% -> 0% in 30
    # iterations).
    lr_finetune: float = 1e-5
    rmsprop_alpha: float = 0.97              # (paper)
    rmsprop_eps: float = 1e-6                # (paper)
    gamma: float = 0.99                      # (paper)
    gae_lambda: float = 0.96                 # (paper)
    entropy_weight: float = 0.01             # (paper)
    update_penalty: float = 1e-4             # eta (paper)
    curriculum_iterations: int = 150_000     # (paper; unused)
    finetune_iterations: int = 25_000        # (paper; unused), for both soft fine-tuning and hard
    curriculum_map_sizes: tuple[int, ...] = (7, 8, 9, 10)  # (paper)
    block_density: tuple[float, float] = (0.0, 0.1)        # (paper)
    water_density: tuple[float, float] = (0.0, 0.1)        # (paper)
    forgiving_object_density: tuple[float, float] = (0.0, 0.15)   # easier (forgiving) world (paper)
    original_object_density: tuple[float, float] = (0.0, 0.3)     # original world (paper)
    curriculum_lengths: tuple[int, ...] = (1, 2, 3, 4)     # (paper); all from the start (DAgger needs no pacing)
    finetune_length: int = 4                 # (paper)
    lr_imitation: float = 1e-3               # imitation warm start (ours)
    soft_pointer_weight: float = 1.0         # soft scheme: weight of -log p_t[current instruction] in imitation (ours)
    teacher_drive_iterations: int = 300      # iterations over which the teacher drives a decaying share of rows (ours)
    # Actor-critic (ours): the baseline alone is fitted first, so the policy gradient does not start from an
    # untrained baseline's noise.
    value_warmup_iterations: int = 50
    analogy: AnalogyConfig = field(default_factory=AnalogyConfig)


def teacher_share(iteration: int, drive_iterations: int, floor: float = 0.0) -> float:
    """DAgger's mixing: the share of rows the teacher drives, falling from 0.5 to `floor` over `drive_iterations`."""
    return floor + (0.5 - floor) * max(0.0, 1.0 - iteration / max(drive_iterations, 1))


def decision_imitation_loss(out: MetaOutput, label: MetaDecision, scheme: str):
    """Imitation of a teacher's (or a recording's) decisions: BCE of the update decision (not in the scheme
    `none`, which updates every step), cross-entropy of the pointer shift at every step and of the subtask
    arguments where the label updates (soft: at every step).
    Returns (loss, {"update", "shift", "subtask"} detached parts)."""
    upd = label.update.float()
    loss_update = F.binary_cross_entropy(out.update_probability.float().clamp(1e-6, 1 - 1e-6), upd)
    loss_shift = F.cross_entropy(out.shift_logits.float(), label.shift_index)
    ce_subtask = (F.cross_entropy(out.verb_logits.float(), label.verb, reduction="none")
               + F.cross_entropy(out.target_logits.float(), label.target, reduction="none"))
    # soft: g_t is drawn with probability c at every step, so the subtask is asked for at every step
    loss_subtask = ce_subtask.mean() if scheme == "soft" else (ce_subtask * upd).sum() / upd.sum().clamp(min=1)
    loss = loss_subtask + loss_shift + (loss_update if scheme != "none" else 0.0)
    return loss, {"update": loss_update.item(), "shift": loss_shift.item(), "subtask": loss_subtask.item()}


def decision_log_probability(out: MetaOutput, decision: MetaDecision, scheme: str):
    """log pi of a step's decisions as the policy gradient of Eq. 11 counts them, and the entropy of the
    subtask arguments, both [B]. Hard: the update decision, plus the shift and the arguments where it updated;
    soft: the arguments; none: the shift and the arguments."""
    logp_subtask = (-F.cross_entropy(out.verb_logits.float(), decision.verb, reduction="none")
                 - F.cross_entropy(out.target_logits.float(), decision.target, reduction="none"))
    logp_shift = -F.cross_entropy(out.shift_logits.float(), decision.shift_index, reduction="none")
    entropy = (torch.distributions.Categorical(logits=out.verb_logits.float()).entropy()
               + torch.distributions.Categorical(logits=out.target_logits.float()).entropy())
    if scheme == "soft":
        return logp_subtask, entropy
    if scheme == "hard":
        c = decision.update.float()
        prob = out.update_probability.float().clamp(1e-6, 1 - 1e-6)
        return c * (logp_subtask + logp_shift) + c * torch.log(prob) + (1 - c) * torch.log(1 - prob), entropy
    return logp_subtask + logp_shift, entropy


class _Driver:
    """Runs the hierarchical agent on a batched world, keeping what a training step needs."""

    def __init__(self, world: BatchedWorld, meta: MetaController, subtask: SubtaskController, seed: int,
                 precision: str):
        self.world, self.meta, self.subtask, self.precision = world, meta, subtask, precision
        world.reset()
        self.agent = HierarchicalAgent(meta, subtask, world, greedy=False, seed=seed)
        self.generator = self.agent.generator
        self.finished: list[tuple[float, bool]] = []
        self._last_teacher = (np.full(world.num_envs, -1), np.full(world.num_envs, -1), np.full(world.num_envs, -1))

    def teacher(self):
        """The scripted Near-Optimal meta controller's decisions: against the agent's current state (hard, none),
        or, for the shift, its own (soft: forward when the world's current instruction changed since the last step,
        update then, when its subtask changed or differs from the agent's). A soft pointer is blended, so shift
        labels computed from its argmax keep it diffuse (docs/experiments.md §5)."""
        w, st = self.world, self.agent.state
        verb_t, target_t = near_optimal_subtasks(w)
        started = st.started.cpu().numpy()
        if self.meta.config.update_scheme == "soft":
            last_instruction, last_verb, last_target = self._last_teacher
            moved = started & (w.current_instruction != last_instruction)
            shift_index = np.where(moved, 2, 1)
            changed = (moved | (verb_t != last_verb) | (target_t != last_target) | ~started
                       | (verb_t != st.verb.cpu().numpy()) | (target_t != st.target.cpu().numpy()))
            self._last_teacher = (w.current_instruction.copy(), verb_t, target_t)
        else:
            shift_index = shift_towards(st.pointer.argmax(1).cpu().numpy(), w.current_instruction) + 1  # into SHIFTS
            changed = ((verb_t != st.verb.cpu().numpy()) | (target_t != st.target.cpu().numpy()) | (shift_index != 1)
                       | ~started)
        return MetaDecision(torch.from_numpy(changed), torch.from_numpy(shift_index), torch.from_numpy(verb_t),
                            torch.from_numpy(target_t))

    @torch.no_grad()
    def step(self, teacher_rows: np.ndarray | None, with_teacher: bool):
        """One env step. Returns the inputs of the meta decision, the decision taken, teacher labels, reward, done,
        on the networks' device."""
        a, w, device = self.agent, self.world, self.agent.device
        obs = w.obs
        label = MetaDecision(*(x.to(device) for x in self.teacher())) if with_teacher else None
        teacher = None if teacher_rows is None or label is None else (torch.from_numpy(teacher_rows).to(device), label)
        obs_now = torch.from_numpy(obs.copy()).to(device)
        step = hierarchical_step(self.meta, self.subtask, torch.from_numpy(a.prev_obs).to(device), obs_now, a.state,
                                 a.memory, a.mask, greedy=False, generator=self.generator, teacher=teacher,
                                 subtask_precision=lambda: autocast(self.precision))
        record = {"obs": obs_now, "termination": step.termination.float(), "state": a.state,
                  "memory_rows": (w.instructions.copy(), w.num_instructions.copy()), "label": label,
                  "instruction": torch.from_numpy(w.current_instruction.copy()).to(device)}
        a.state = step.state
        a.prev_obs = obs.copy()
        _, reward, done, info = w.step(step.action.cpu().numpy())
        if done.any():
            rows = np.flatnonzero(done)
            a.reset(rows)
            self.finished += list(zip(info.episode_return[rows].tolist(), info.success[rows].tolist()))
        record.update(decision=step.decision, reward=torch.from_numpy(reward).to(device),
                      done=torch.from_numpy(done).to(device), value=step.out.value.detach())
        return record


def _soft_pointer_loss(out: MetaOutput, state: MetaState, records) -> torch.Tensor:
    """-log p_t[k] of Algorithm 2's blended pointer p_t = c p~_t + (1 - c) p_{t-1} at the world's current
    instruction k."""
    wanted = torch.cat([r["instruction"] for r in records]).clamp(max=state.pointer.shape[1] - 1)[:, None]
    c = out.update_probability.float()[:, None]
    pointer = c * out.candidate_pointer.float() + (1 - c) * state.pointer
    return -pointer.gather(1, wanted).clamp(min=1e-6).log().mean()


def _stack_states(records):
    return type(records[0]["state"])(*(torch.cat([r["state"][i] for r in records]) for i in range(5)))


def _memory(meta, records):
    ins = np.concatenate([r["memory_rows"][0] for r in records])
    num = np.concatenate([r["memory_rows"][1] for r in records])
    return meta.encode_instructions(ins, num)


def instruction_world(cfg: MetaTrainingConfig, n, seed, forgiving: bool, lengths,
                      max_objects_per_type: int) -> BatchedWorld:
    """Training worlds of instruction lists of the train split (`max_objects_per_type`: see MetaRunOptions)."""
    return BatchedWorld(n, WorldConfig(
        split="train", num_instructions=tuple(lengths), map_sizes=cfg.curriculum_map_sizes,
        block_density=cfg.block_density, water_density=cfg.water_density, forgiving=forgiving,
        object_density=cfg.forgiving_object_density if forgiving else cfg.original_object_density,
        max_objects_per_type=max_objects_per_type), seed=seed)


def train_meta(cfg: MetaTrainingConfig = MetaTrainingConfig(), options: MetaRunOptions = MetaRunOptions()) -> Path:
    """Run (or resume) imitation then actor-critic; returns the best checkpoint's path (by validation)."""
    subtask = SubtaskController.load(options.subtask_checkpoint).eval()  # (before seeding: it builds a model)
    for p in subtask.parameters():
        p.requires_grad_(False)
    out = start_run(options)
    subtask.to(options.device)
    meta = MetaController(MetaControllerConfig(update_scheme=options.update_scheme))
    if options.init_checkpoint:
        load_checkpoint(options.init_checkpoint, MetaController.checkpoint_kind).load_into(meta, check_config=False)
    meta.to(options.device)
    regularizer = AnalogyRegularizer(cfg.analogy, seed=options.seed) if options.analogy else None

    def lr_at(iteration):
        return cfg.lr_imitation if iteration < options.imitation_iterations else cfg.lr_finetune

    run = RunLoop(options, out, options.imitation_iterations + options.actor_critic_iterations)
    # One RMSprop for both phases, only its learning rate changed at the switch: a fresh one's first steps
    # (zero squared-gradient averages) are ~6x the learning rate on every parameter.
    optimizer = run.resume(meta, lambda _: torch.optim.RMSprop(meta.parameters(), lr=lr_at(0), alpha=cfg.rmsprop_alpha,
                                                               eps=cfg.rmsprop_eps))
    selection = {"select_split": options.select_split, "select_metric": options.select_metric}
    if (run.resumed.get("select_split", "train"), run.resumed.get("select_metric", "success")) != \
            (options.select_split, options.select_metric):
        run.best_score = -float("inf")  # a score on another split, or of another metric, does not compare
    fresh = run.iteration == 0 and options.init_checkpoint is None
    if regularizer is not None and fresh and options.analogy_pretrain_steps:
        regularizer.pretrain(meta.embed, [meta.verb_embedding, meta.object_embedding], options.analogy_pretrain_steps)
    (out / "run.json").write_text(json.dumps({"train_config": cfg.to_dict(), "options": asdict(options)}, indent=2))

    def make_driver(it):
        imitation = it < options.imitation_iterations
        lengths = list(cfg.curriculum_lengths) if imitation else [cfg.finetune_length]
        rows = options.num_envs if imitation else options.actor_critic_num_envs
        world = instruction_world(cfg, rows, options.seed * 7919 + it, forgiving=False, lengths=lengths,
                                  max_objects_per_type=options.max_objects_per_type)
        return _Driver(world, meta, subtask, options.seed + it, options.precision)

    driver = make_driver(run.iteration)
    rng = np.random.default_rng(options.seed + run.iteration)
    recent = RecentEpisodes(500)

    def evaluate(iteration):
        split = options.select_split
        res = evaluate_meta(meta, subtask, split, options.eval_episodes, seed=4242)
        print(f"  {split} split ({get_split(split).max_instructions} instructions, original world): "
              f"reward {res['reward']:.2f} success {res['success']:.3f}", flush=True)
        run.log({f"eval/{split}_success": res["success"], f"eval/{split}_reward": res["reward"]})
        return res[options.select_metric], {"eval": res, "eval_split": split}

    record = {"precision": options.precision, "subtask_checkpoint": options.subtask_checkpoint}
    for iteration in run.iterations(evaluate, record, latest_record=selection):
        imitation = iteration < options.imitation_iterations
        if optimizer.param_groups[0]["lr"] != lr_at(iteration):   # the switch to actor-critic
            optimizer.param_groups[0]["lr"] = lr_at(iteration)
            driver = make_driver(iteration)
        share = teacher_share(iteration, cfg.teacher_drive_iterations) if imitation else 0.0
        teacher_rows = rng.random(driver.world.num_envs) < share
        steps = options.rollout_steps if imitation else options.actor_critic_rollout_steps
        records = [driver.step(teacher_rows, with_teacher=imitation) for _ in range(steps)]
        batch = _MetaBatch.of(meta, records)
        if imitation:
            policy_loss = loss = _imitation_loss(meta, batch, records, options, cfg)
        else:
            warming = iteration - options.imitation_iterations < cfg.value_warmup_iterations
            policy_loss, loss = _actor_critic_loss(meta, batch, records, driver, options, cfg, warming)
        am_terms = update(meta, optimizer, loss, regularizer)
        recent.take(driver)
        run.iteration_done(len(records) * driver.world.num_envs, lambda: (
            f"[{'imitation' if imitation else 'a2c'}] it {run.iteration}/{run.total} env_steps {run.samples} "
            f"loss {policy_loss.item():.3f} train_success {recent.success:.3f} return {recent.mean_return:.2f}",
            {"loss/policy": policy_loss.item(), "train/success": recent.success, "train/return": recent.mean_return,
             **{f"analogy/{k}": v for k, v in am_terms.items()}}))
    return out / "best.pt"


@dataclass
class _MetaBatch:
    """A rollout's T steps of B rows, stacked to [T*B, ...]: the meta controller's inputs and its decisions."""
    obs: torch.Tensor
    termination: torch.Tensor
    state: MetaState
    memory: torch.Tensor
    mask: torch.Tensor
    decision: MetaDecision

    @classmethod
    def of(cls, meta: MetaController, records) -> "_MetaBatch":
        state = _stack_states(records)
        memory, mask = _memory(meta, records)
        return cls(torch.cat([r["obs"] for r in records]), torch.cat([r["termination"] for r in records]), state,
                   memory, mask, MetaDecision(*(torch.cat([r["decision"][i] for r in records]) for i in range(4))))

    def forward(self, meta: MetaController, shift_index: torch.Tensor, precision: str) -> MetaOutput:
        with autocast(precision):
            return meta(self.obs, self.termination, self.state, self.memory, self.mask, shift_index=shift_index)


def _imitation_loss(meta, batch: _MetaBatch, records, options: MetaRunOptions, cfg: MetaTrainingConfig):
    """DAgger: the decisions' imitation loss against the teacher's labels (soft: and its blended pointer's)."""
    label = MetaDecision(*(torch.cat([r["label"][i] for r in records]) for i in range(4)))
    out = batch.forward(meta, label.shift_index, options.precision)
    loss, _ = decision_imitation_loss(out, label, options.update_scheme)
    if options.update_scheme == "soft":
        # Algorithm 2 is differentiable in c and l: the blended pointer is asked to sit on the instruction
        loss = loss + cfg.soft_pointer_weight * _soft_pointer_loss(out, batch.state, records)
    return loss


def _actor_critic_loss(meta, batch: _MetaBatch, records, driver: _Driver, options: MetaRunOptions,
                       cfg: MetaTrainingConfig, warming: bool):
    """Eq. 11 with GAE on the rollout: (the policy-gradient loss, the loss to minimise: the baseline's alone
    while `warming`)."""
    reward = torch.stack([r["reward"] for r in records])
    done = torch.stack([r["done"] for r in records])
    values = torch.stack([r["value"] for r in records])
    with torch.no_grad():
        last = meta(torch.from_numpy(driver.world.obs), torch.ones(driver.world.num_envs), driver.agent.state,
                    driver.agent.memory, driver.agent.mask).value.float()
    adv, returns = normalized_gae(reward, values.float(), done, last, cfg.gamma, cfg.gae_lambda)
    out = batch.forward(meta, batch.decision.shift_index, options.precision)
    logp, entropy = decision_log_probability(out, batch.decision, options.update_scheme)
    pg = -(logp * adv).mean()
    if options.update_scheme == "hard":
        pg = pg + cfg.update_penalty * out.update_probability.float().clamp(1e-6, 1 - 1e-6).mean()
    entropy = entropy.mean()
    value_loss = 0.5 * (out.value.float() - returns).pow(2).mean()
    return pg, value_loss if warming else pg + value_loss - cfg.entropy_weight * entropy


def evaluate_meta(meta, subtask, split="train", episodes=500, seed=0, forgiving=False, greedy=True,
                  num_instructions=None):
    from hcrl_ros.training.evaluation import quick_check
    return quick_check(lambda world, seed_, checkpoint=None: HierarchicalAgent(meta, subtask, world, greedy=greedy,
                                                                              seed=seed_),
                       split, episodes, seed, forgiving, num_instructions)


def subtask_checkpoint_of(meta_checkpoint, override: str | None = None) -> str:
    """The subtask controller a meta controller checkpoint runs with: `override`, else the one recorded in
    it at training, else the shipped one."""
    return (override or load_checkpoint(meta_checkpoint, MetaController.checkpoint_kind).extra.get("subtask_checkpoint")
            or "models/subtask_controller.pt")


def build_hierarchical_agent(world, seed, checkpoint, subtask_checkpoint: str | None = None, greedy: bool = True,
                             device: str = "cpu"):
    """`hcrl eval --agent hierarchical --checkpoint META.pt`: the meta controller of the checkpoint on top of
    the subtask controller it was trained with (recorded in the checkpoint), or `subtask_checkpoint`, both on
    `device`."""
    meta = MetaController.load(checkpoint, map_location=device)
    subtask = SubtaskController.load(subtask_checkpoint_of(checkpoint, subtask_checkpoint), map_location=device)
    return HierarchicalAgent(meta, subtask, world, greedy=greedy, seed=seed)


def build_scripted_meta_agent(world, seed, checkpoint, device: str = "cpu"):
    """`hcrl eval --agent near-optimal-meta --checkpoint SUBTASK.pt`: the scripted Near-Optimal meta
    controller over that subtask controller (on `device`), the ceiling of a learned meta controller over it."""
    return ScriptedMetaAgent(SubtaskController.load(checkpoint, map_location=device), world, seed=seed)
