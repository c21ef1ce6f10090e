"""Training and evaluating the subtask controller (paper section 4, appendices E.1 and F), top to bottom.

Phase 1, policy distillation (Eq. 8): the student acts in a batch of single-subtask episodes drawn from the
30 seen subtasks; at every state it is pulled towards the teacher's action distribution (the subtask expert's
uniform distribution over optimal actions by default) with KL(teacher || student), and trained to predict
termination (binary cross-entropy, weight alpha). Phase 2, actor-critic fine-tuning with GAE (Eq. 9) on the
world's reward, termination loss kept. Both phases add the analogy-making regularizer xi * L_AM (Eq. 10) on
the subtask embedding, sampled over the arguments of all 45 subtasks (never their experience). The 6
validation subtasks pick the checkpoint that is kept as `best.pt`.

Termination labels come from the world's rules: the transition into a state accomplished the subtask. An
episode ends when its subtask is done, so the terminal observation is the one state labelled 1 and is added
to the batch for the termination loss only.

Instruction lists of seen instructions, the scripted meta controller choosing the subtask (`ListSubtasks`),
can take part of the batch: in a termination-only run (`termination_only`: the policy frozen, only a separate
termination network trained; `termination_list_share`), where every step is a labelled example
(`_ListRollout`), or in actor-critic (`actor_critic_list_share`), where each subtask the scripted controller
asks is an episode paying what a single-subtask episode pays.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.analogy import AnalogyRegularizer
from hcrl_ros.agents.checkpoint import load_checkpoint
from hcrl_ros.agents.config import SubtaskControllerConfig, SubtaskTrainingConfig
from hcrl_ros.agents.placement import device_of, draw
from hcrl_ros.agents.subtask_controller import SubtaskController, TeacherBank
from hcrl_ros.world.experts import blocked_moves, detour_states, near_optimal_subtasks, subtask_expert
from hcrl_ros.world.objects import FIRST_MOVE, LIST_DONE_REWARD, NUM_OBJECTS, NUM_VERBS, PICK_UP, TRANSFORM
from hcrl_ros.world.tasks import (
    SUBTASK_SETS, TABLE4_NUM_VERBS, TABLE4_SUBTASK_SETS, same_interact_group, subtask_name,
)
from hcrl_ros.world.world import AskedSubtaskWorld, BatchedWorld, WorldConfig
from hcrl_ros.training.evaluation import episode_quota
from hcrl_ros.training.optim import actor_critic_terms, update
from hcrl_ros.training.run_loop import RecentEpisodes, RunLoop, log_scalars, start_run
from hcrl_ros.precision import autocast
from hcrl_ros.training.run_options import SubtaskRunOptions


def subtask_world(cfg: SubtaskTrainingConfig, num_envs: int, seed: int, subtasks="seen",
                  map_sizes=None) -> BatchedWorld | AskedSubtaskWorld:
    """Single-subtask episodes of a Table 6 set (or pairs), or of a Table 4 set (`TABLE4_SUBTASK_SETS`)."""
    table4 = isinstance(subtasks, str) and subtasks in TABLE4_SUBTASK_SETS
    config = WorldConfig(
        subtasks=None if table4 else subtasks, map_sizes=map_sizes or cfg.curriculum_map_sizes,
        block_density=cfg.block_density, water_density=cfg.water_density, object_density=cfg.object_density)
    return AskedSubtaskWorld(num_envs, subtasks, config, seed) if table4 else BatchedWorld(num_envs, config, seed=seed)


class SubtaskRollout:
    """The student acting in a batch of subtask episodes; yields training batches of `steps` steps, on the
    model's device (each step's observations go there once; its actions are drawn, and stepped, on the CPU)."""

    def __init__(self, world: BatchedWorld, model, generator: torch.Generator, precision: str, teacher=None):
        """`model`: the network that acts (a SubtaskController, or a TeacherBank being trained); `teacher`:
        a TeacherBank to distil from (on the model's device), or None for the subtask expert."""
        self.world, self.model, self.generator, self.teacher = world, model, generator, teacher
        self.precision, self.device = precision, device_of(model)
        self.obs = world.reset().copy()
        self.prev = self.obs.copy()
        self.finished: list[tuple[float, bool]] = []  # (return, success) of episodes ended since last read

    def _teacher(self, obs_pair, verb, target) -> tuple[torch.Tensor, torch.Tensor]:
        """The teacher in the current states (`obs_pair` on the device): (action distribution [B, 13], the
        action it takes [B]), on the CPU. The subtask expert: uniform over its optimal actions, and its own
        pick; a teacher bank: its policy, and a sample of it."""
        if self.teacher is None:
            action, optimal = subtask_expert(self.obs, verb.numpy(), target.numpy())
            return torch.from_numpy(optimal / optimal.sum(1, keepdims=True)).float(), torch.from_numpy(action)
        with torch.no_grad(), autocast(self.precision):
            logits = self.teacher(obs_pair, verb, target).logits
        probs = torch.softmax(logits.float(), -1).cpu()
        return probs, torch.multinomial(probs, 1, generator=self.generator).squeeze(1)

    def collect(self, steps: int, with_teacher: bool, teacher_action_prob: float = 0.0, *,
                differentiable: bool = False, bootstrap: bool = True):
        """`steps` steps of every episode: ([T, B, ...] tensors, the terminal states for the termination loss
        or None). `differentiable`: the acting forward passes keep their graph, and batch["output"] (a
        SubtaskOutput over the T*B states, T-major) is what the update differentiates, instead of running
        the network on the same states again. `bootstrap`: the value of the state after the last step
        (batch["last_value"], for GAE; distillation needs none)."""
        w, device = self.world, self.device
        batch = {k: [] for k in ("prev", "obs", "verb", "target", "action", "teacher", "reward", "done",
                                 "value", "logp")}
        # Terminal states (for the termination loss only); every state in `batch` is non-terminal (label 0).
        term = {"prev": [], "obs": [], "verb": [], "target": [], "label": []}
        outputs = []
        for _ in range(steps):
            verb, target = (torch.as_tensor(x) for x in w.current_subtask())
            obs_pair = (torch.from_numpy(self.prev).to(device), torch.from_numpy(self.obs).to(device))
            with torch.set_grad_enabled(differentiable), autocast(self.precision):
                out = self.model(obs_pair, verb, target)
            if differentiable:
                outputs.append(out)
            probs = torch.softmax(out.logits.detach().float(), -1).cpu()
            action = torch.multinomial(probs, 1, generator=self.generator).squeeze(1)
            if with_teacher:
                teacher_probs, teacher_action = self._teacher(obs_pair, verb, target)
                batch["teacher"].append(teacher_probs)
                if teacher_action_prob > 0:
                    # Early in distillation the student's own (collapsed) policy explores badly: act with
                    # the teacher on a share of steps and uniformly at random on as many.
                    u = torch.rand(len(action), generator=self.generator)
                    explore = torch.randint(0, probs.shape[1], action.shape, generator=self.generator)
                    action = torch.where(u < teacher_action_prob, teacher_action,
                                         torch.where(u < 2 * teacher_action_prob, explore, action))
            batch["prev"].append(obs_pair[0])
            batch["obs"].append(obs_pair[1])
            batch["verb"].append(verb)
            batch["target"].append(target)
            batch["action"].append(action)
            batch["value"].append(out.value.detach().float().cpu())
            batch["logp"].append(torch.log(probs.gather(1, action[:, None]).squeeze(1) + 1e-12))
            next_obs, reward, done, info = w.step(action.numpy())
            batch["reward"].append(torch.from_numpy(reward))
            batch["done"].append(torch.from_numpy(done))
            if done.any():
                rows = np.flatnonzero(done)
                # The state an episode ends in is labelled by whether the subtask was done (success).
                term["prev"].append(torch.from_numpy(self.obs[rows]))
                term["obs"].append(torch.from_numpy(info.terminal_observation[rows]))
                term["verb"].append(verb[rows])
                term["target"].append(target[rows])
                term["label"].append(torch.from_numpy(info.success[rows]).float())
                self.finished += list(zip(info.episode_return[rows].tolist(), info.success[rows].tolist()))
            # A new episode repeats its frame 0; a subtask that follows another in a list sees the real last one.
            restarted = info.list_done if isinstance(info, ListSubtaskInfo) else done
            self.prev = np.where(restarted[:, None, None, None], next_obs, self.obs)
            self.obs = next_obs.copy()
        stacked = {k: torch.stack(v).to(device) for k, v in batch.items() if v}          # [T, B, ...]
        if bootstrap:
            verb, target = (torch.as_tensor(x) for x in w.current_subtask())
            with torch.no_grad(), autocast(self.precision):
                stacked["last_value"] = self.model((torch.from_numpy(self.prev).to(device),
                                                    torch.from_numpy(self.obs).to(device)), verb, target).value.float()
        if differentiable:
            stacked["output"] = type(outputs[0])(*(torch.cat(parts) for parts in zip(*outputs)))  # [T*B, ...]
        terms = {k: torch.cat(v).to(device) for k, v in term.items()} if term["label"] else None  # [N, ...]
        return stacked, terms


@dataclass
class ListSubtaskInfo:
    """What `ListSubtasks.step` tells of each row's subtask episode ([B] arrays, as StepInfo's)."""
    success: np.ndarray               # bool: the step accomplished the row's subtask g_t
    terminal_observation: np.ndarray  # [B, 18, G, G]: the state the step led to (before a finished list's reset)
    episode_return: np.ndarray        # float: the subtask episode's return so far (final for ended rows)
    list_done: np.ndarray             # bool: the instruction list's episode ended (the world reset the row)


class ListSubtasks:
    """Instruction-list worlds as a stream of subtask episodes, for the subtask controller: the scripted
    Near-Optimal meta controller chooses each row's subtask g_t every step (the current instruction's, or
    [transform, enemy] when an enemy comes close), as a meta controller puts the subtask controller through
    them, with instructions following one another on one map and other instructions' objects left around.

    It has the interface SubtaskRollout steps (`reset`, `current_subtask`, `step`): a row's subtask episode
    ends when g_t is accomplished, when the scripted controller switches to another subtask, or when the
    list ends. Its reward is the world's, with the list's +1 moved to each accomplished subtask (what a
    single-subtask episode pays)."""

    def __init__(self, world: BatchedWorld):
        self.world, self.num_envs = world, world.num_envs
        self.subtask = None
        self.episode_return = np.zeros(world.num_envs)

    def reset(self) -> np.ndarray:
        obs = self.world.reset()
        self.subtask = near_optimal_subtasks(self.world)
        self.episode_return[:] = 0.0
        return obs

    def current_subtask(self) -> tuple[np.ndarray, np.ndarray]:
        return self.subtask

    def step(self, action: np.ndarray):
        verb, target = self.subtask
        obs, reward, list_done, info = self.world.step(action)
        accomplished = info.subtask_done(verb, target)
        reward = reward + LIST_DONE_REWARD * (accomplished.astype(np.float32) - (list_done & info.success))
        self.subtask = near_optimal_subtasks(self.world)
        switched = (self.subtask[0] != verb) | (self.subtask[1] != target)
        ended = accomplished | switched | list_done
        self.episode_return += reward
        terminal = np.where(list_done[:, None, None, None], info.terminal_observation, obs) if list_done.any() \
            else obs.copy()
        out = ListSubtaskInfo(accomplished, terminal, self.episode_return.copy(), list_done)
        self.episode_return[ended] = 0.0
        return obs, reward.astype(np.float32), ended, out


class _ListRollout:
    """The (frozen) policy acting in `ListSubtasks`, one step a call: each step gives one termination example,
    the pair (s_t, s_t+1) under g_t, labelled by whether the step accomplished g_t: what the hierarchical
    agent asks beta at t + 1."""

    def __init__(self, world: BatchedWorld, model: SubtaskController, generator: torch.Generator, precision: str):
        self.lists, self.model, self.generator, self.precision = ListSubtasks(world), model, generator, precision
        self.device = device_of(model)
        self.obs = self.lists.reset().copy()
        self.prev = self.obs.copy()
        self.done = np.zeros(world.num_envs, dtype=bool)  # [B] which list episodes the last step ended

    def collect(self) -> dict[str, torch.Tensor]:
        """The step's examples, on the model's device."""
        verb, target = self.lists.current_subtask()
        device = self.device
        with torch.no_grad(), autocast(self.precision):
            logits = self.model((torch.from_numpy(self.prev).to(device), torch.from_numpy(self.obs).to(device)),
                                torch.from_numpy(verb), torch.from_numpy(target)).logits
        action = draw(logits.float().softmax(-1), self.generator).cpu()
        before = self.obs.copy()
        next_obs, _, _, info = self.lists.step(action.numpy())
        self.prev = np.where(info.list_done[:, None, None, None], next_obs, before)
        self.obs = next_obs.copy()
        self.done = info.list_done
        examples = {"prev": torch.from_numpy(before), "obs": torch.from_numpy(info.terminal_observation),
                    "verb": torch.from_numpy(verb), "target": torch.from_numpy(target),
                    "label": torch.from_numpy(info.success).float()}
        return {k: v.to(device) for k, v in examples.items()}


def _concat_terms(terms: dict | None, more: dict) -> dict:
    return more if terms is None else {k: torch.cat([terms[k], more[k]]) for k in terms}


def _termination_loss(model, batch_logits, terms, positive_weight: float = 1.0):
    """Mean binary cross-entropy over the batch's states (all non-terminal) and the labelled states of
    `terms` (terminal states, and list-world steps), those labelled 1 weighted `positive_weight`."""
    total = F.binary_cross_entropy_with_logits(batch_logits, torch.zeros_like(batch_logits), reduction="sum")
    count = batch_logits.numel()
    if terms is not None:
        logit = model.termination_logit((terms["prev"], terms["obs"]), terms["verb"], terms["target"]).float()
        weight = 1.0 + (positive_weight - 1.0) * terms["label"]
        total = total + F.binary_cross_entropy_with_logits(logit, terms["label"], weight=weight, reduction="sum")
        count += len(terms["label"])
    return total / count


def _with_max_block_density(train_cfg: SubtaskTrainingConfig, max_block_density: float | None):
    """`train_cfg` with its training worlds' share of blocks drawn up to `max_block_density` (None: as it is)."""
    if max_block_density is None:
        return train_cfg
    if not train_cfg.block_density[0] <= max_block_density <= 0.5:  # denser maps are rarely connected
        raise ValueError(f"max_block_density must be in [{train_cfg.block_density[0]}, 0.5], got {max_block_density}")
    return dataclasses.replace(train_cfg, block_density=(train_cfg.block_density[0], max_block_density))


def _initial_model(options: SubtaskRunOptions) -> tuple[SubtaskController, dict]:
    """The controller a run starts from (--init, or a new one of the options' shape), and where its weights
    came from (kept in best.pt and latest.pt)."""
    origin = {}
    if options.init_checkpoint:
        model = SubtaskController.load(options.init_checkpoint)
        record = load_checkpoint(options.init_checkpoint, SubtaskController.checkpoint_kind).extra
        origin = {"init_checkpoint": str(options.init_checkpoint),
                  "init_record": {k: v for k, v in record.items() if k != "optimizer"}}
    else:
        model = SubtaskController(SubtaskControllerConfig(
            architecture=options.architecture, pool_stride=options.pool_stride,
            conv1_activation=options.conv1_activation, separate_termination=options.separate_termination,
            **({"num_verbs": TABLE4_NUM_VERBS} if options.table4 else {})))
    if options.table4 and options.init_checkpoint and model.config.num_verbs == NUM_VERBS:
        # A 3-verb controller (e.g. Table 1's) gets an `interact` row, starting at the mean of the two
        # verbs it stands for; the weights it learned for the original subtasks carry over.
        model = SubtaskController.with_verbs(model, [(PICK_UP, TRANSFORM)])
        origin["widened_to_verbs"] = TABLE4_NUM_VERBS
    if options.table4 and model.config.num_verbs != TABLE4_NUM_VERBS:
        raise ValueError(f"table4 needs a controller of {TABLE4_NUM_VERBS} verbs, the initial one has "
                         f"{model.config.num_verbs}")
    if options.termination_only and not model.config.separate_termination:
        raise ValueError("termination_only needs a controller with a separate termination network")
    return model, origin


def _rollouts(train_cfg: SubtaskTrainingConfig, options: SubtaskRunOptions, model: SubtaskController,
              iteration: int, train_set: str, origin: dict):
    """What a run (resumed at `iteration`) acts in: (its single-subtask episodes, led by the teacher bank of
    `options.teacher_checkpoint` where there is one (recorded in `origin`), a termination-only run's list rows,
    actor-critic's list rows), the last two None without their share of the rows."""
    seed = options.seed * 1000 + iteration
    generator = torch.Generator().manual_seed(seed)
    list_envs = int(round(options.num_envs * options.termination_list_share))
    ac_list_envs = int(round(options.num_envs * options.actor_critic_list_share))
    world = subtask_world(train_cfg, options.num_envs - list_envs - ac_list_envs, seed=seed, subtasks=train_set)
    list_world = WorldConfig(split="train", max_objects_per_type=0)  # no cap, as the meta controller's worlds
    lists = _ListRollout(BatchedWorld(list_envs, list_world, seed=seed + 1), model, generator,
                         options.precision) if list_envs else None
    ac_lists = SubtaskRollout(ListSubtasks(BatchedWorld(ac_list_envs, list_world, seed=seed + 2)), model, generator,
                              options.precision) if ac_list_envs else None
    teacher = None
    if options.teacher_checkpoint:
        teacher = TeacherBank.load(options.teacher_checkpoint, map_location=options.device).eval()
        for p in teacher.parameters():
            p.requires_grad_(False)
        origin["teacher_checkpoint"] = str(options.teacher_checkpoint)
    return SubtaskRollout(world, model, generator, options.precision, teacher), lists, ac_lists


def _subtask_losses(model, batch, terms, distilling: bool, options: SubtaskRunOptions,
                    train_cfg: SubtaskTrainingConfig):
    """The losses on a rollout batch (its differentiable outputs): (policy, value, entropy (None in
    distillation), termination)."""
    out = batch["output"]
    with autocast(options.precision):
        term_loss = _termination_loss(model, out.termination_logit.float(), terms, options.termination_positive_weight)
    logp_all = torch.log_softmax(out.logits.float(), -1)
    if distilling:
        teacher = batch["teacher"].reshape(-1, batch["teacher"].shape[-1])
        # No value loss here (Eq. 8 has none): on the shared trunk it slowed distillation several-fold.
        return -(teacher * logp_all).sum(-1).mean(), torch.zeros(()), None, term_loss  # KL(teacher || student) + c
    return (*actor_critic_terms(logp_all, out.value.float(), batch, train_cfg), term_loss)


def _with_list_rows(model, ac_lists: SubtaskRollout, steps: int, options: SubtaskRunOptions,
                    train_cfg: SubtaskTrainingConfig, single: tuple):
    """Actor-critic's `single` (policy, value, entropy, termination) losses of the single-subtask rows, each
    blended with the list rows' own (a rollout of `steps` of theirs) by their share of the rows."""
    list_batch, list_terms = ac_lists.collect(steps, with_teacher=False, differentiable=True)
    list_out = list_batch["output"]
    list_ac = actor_critic_terms(torch.log_softmax(list_out.logits.float(), -1), list_out.value.float(), list_batch,
                                 train_cfg)
    with autocast(options.precision):
        list_term_loss = _termination_loss(model, list_out.termination_logit.float(), list_terms,
                                           options.termination_positive_weight)
    w = ac_lists.world.num_envs / options.num_envs
    return tuple((1 - w) * a + w * b for a, b in zip(single, (*list_ac, list_term_loss)))


def train_subtask(train_cfg: SubtaskTrainingConfig = SubtaskTrainingConfig(),
                  options: SubtaskRunOptions = SubtaskRunOptions()) -> Path:
    """Run (or resume) both phases; returns the path of the best checkpoint."""
    out = start_run(options)
    train_cfg = _with_max_block_density(train_cfg, options.max_block_density)
    model, origin = _initial_model(options)
    model.to(options.device)
    # What is trained: everything, or the termination network alone (its embedding the only one regularized).
    trained = model.termination_network if options.termination_only else model
    embeddings = model.embeddings()[-1:] if options.termination_only else model.embeddings()
    n_distill = options.distillation_iterations if options.distillation_iterations is not None \
        else train_cfg.distillation_iterations
    n_ac = options.actor_critic_iterations if options.actor_critic_iterations is not None \
        else train_cfg.actor_critic_iterations
    # Table 4: the sampler sees all 60 subtasks' arguments but asserts analogies within a group only.
    analogy_set = dict(subtasks=TABLE4_SUBTASK_SETS["table4_all"], allow=same_interact_group) if options.table4 else {}
    regularizer = AnalogyRegularizer(train_cfg.analogy, seed=options.seed, **analogy_set) if options.analogy else None
    train_set, validation_set = ("table4_train", "table4_train") if options.table4 else ("seen", "validation")
    lr_distillation, lr_actor_critic = options.lr or train_cfg.lr_distillation, options.lr or train_cfg.lr_actor_critic

    def make_optimizer(lr):
        if options.optimizer == "adam":
            return torch.optim.Adam(trained.parameters(), lr=lr)
        return torch.optim.RMSprop(trained.parameters(), lr=lr, alpha=train_cfg.rmsprop_alpha,
                                   eps=train_cfg.rmsprop_eps)

    run = RunLoop(options, out, n_distill + n_ac)
    optimizer = run.resume(model, lambda it: make_optimizer(lr_distillation if it < n_distill else lr_actor_critic))
    fresh = run.iteration == 0 and not options.init_checkpoint
    if regularizer is not None and fresh and options.analogy_pretrain_steps:
        for embed, parameters in embeddings:
            terms = regularizer.pretrain(embed, parameters, options.analogy_pretrain_steps)
            print(f"analogy pre-training of the subtask embedding: {terms}", flush=True)
    rollout, lists, ac_lists = _rollouts(train_cfg, options, model, run.iteration, train_set, origin)
    (out / "run.json").write_text(json.dumps({"train_config": train_cfg.to_dict(), "options": asdict(options)},
                                             indent=2))
    recent = RecentEpisodes(500)

    def evaluate(iteration):
        res, score = validate(model, options.eval_episodes, run.writer, iteration, subtask_set=validation_set)
        return score, {"validation": res}

    record = {"precision": options.precision, "analogy": options.analogy, "table4": options.table4, **origin}
    for iteration in run.iterations(evaluate, record):
        distilling = iteration < n_distill
        if iteration == n_distill and optimizer.param_groups[0]["lr"] != lr_actor_critic:
            optimizer = run.optimizer = make_optimizer(lr_actor_critic)
        mix = options.teacher_action_prob * max(0.0, 1.0 - iteration / max(options.teacher_action_iterations, 1))
        if options.termination_only:
            mix = 0.0  # the policy alone: its own states are the ones to recognise the end of
        steps = options.distillation_rollout_steps if distilling else options.rollout_steps
        # The acting forward passes are the ones differentiated: the weights do not change during a rollout.
        batch, terms = rollout.collect(steps, with_teacher=distilling, teacher_action_prob=mix if distilling else 0.0,
                                       differentiable=True, bootstrap=not distilling)
        samples = batch["action"].numel()
        if lists is not None:
            terms = _concat_terms(terms, lists.collect())
            samples += lists.lists.num_envs
        policy_loss, value_loss, entropy, term_loss = _subtask_losses(model, batch, terms, distilling, options,
                                                                       train_cfg)
        if distilling:
            loss = policy_loss
        else:
            if ac_lists is not None:
                policy_loss, value_loss, entropy, term_loss = _with_list_rows(
                    model, ac_lists, steps, options, train_cfg, (policy_loss, value_loss, entropy, term_loss))
                samples += steps * ac_lists.world.num_envs
            loss = policy_loss + value_loss - train_cfg.entropy_at(iteration - n_distill) * entropy
        if options.termination_only:
            loss = 0.0  # the policy's losses stay diagnostics
        am_terms = update(trained, optimizer, loss + train_cfg.termination_weight * term_loss, regularizer,
                          [embed for embed, _ in embeddings])
        recent.take(rollout)
        run.iteration_done(samples, lambda: (
            f"[{'distill' if distilling else 'a2c'}] it {run.iteration}/{run.total} env_steps {run.samples} "
            f"policy {policy_loss.item():.3f} term {term_loss.item():.4f} "
            f"am {float(am_terms.get('am', 0.0)):.3f} train_success {recent.success:.3f}",
            {"loss/policy": policy_loss.item(), "loss/termination": term_loss.item(),
             "loss/value": value_loss.item(), "train/success": recent.success,
             **{f"analogy/{k}": v for k, v in am_terms.items()}}))
    return out / "best.pt"


def validate(model: SubtaskController, episodes: int, writer=None, iteration: int = 0, log=print,
             subtask_set: str = "validation"):
    """Evaluate on the 6 validation subtasks (fixed seed; a Table 4 run: on its training set, as its unseen
    subtasks must not pick the model), log the figures; returns (result, score) with score = success +
    termination accuracy (+ reward / 1000 to break ties), the number that picks `best.pt`."""
    res = evaluate_subtask(model, subtask_set, episodes, seed=12345)
    log(f"  validation: success {res['success']:.3f} accuracy {res['accuracy']:.3f} reward {res['reward']:.3f}",
        flush=True)
    log_scalars(writer, iteration, {f"validation/{k}": res[k] for k in ("success", "accuracy", "reward")})
    return res, res["success"] + res["accuracy"] + 1e-3 * res["reward"]


@torch.no_grad()
def evaluate_subtask(model: SubtaskController, subtask_set: str = "seen", episodes: int = 1000, seed: int = 0,
                     num_envs: int = 250, map_sizes=(10,), train_cfg: SubtaskTrainingConfig = SubtaskTrainingConfig(),
                     greedy: bool = False, per_subtask: bool = False, action_quality: bool = False):
    """Table 1's figures on one subtask set: mean reward, success rate, and termination accuracy — the share
    of episodes whose termination prediction (beta >= 0.5) is right at every state, the last included.
    The policy samples its actions, as in training (`greedy=True`: argmax; a deterministic policy can loop
    forever where it is unsure). Each of `num_envs` rows runs a fixed number of episodes (no bias to short
    ones). `per_subtask=True` adds "per_subtask": for each subtask, its episodes, success, accuracy and
    the two ways termination goes wrong — a false alarm (beta >= 0.5 before the end) and a missed end
    (beta < 0.5 in the state that accomplished the subtask). `action_quality=True` adds "action_quality":
    the policy's mean probability on the subtask expert's optimal actions and on moves into a block or off
    the grid, over every step taken (where its steps go, beside the reward), and that second figure split by
    `detour_states` (the shortest path goes round a block) and the other steps; and the share of episodes that
    meet a detour state, with the success rate of those and of the others."""
    if subtask_set not in SUBTASK_SETS and subtask_set not in TABLE4_SUBTASK_SETS:
        raise ValueError(f"unknown subtask set {subtask_set!r} "
                         f"(known: {', '.join([*SUBTASK_SETS, *TABLE4_SUBTASK_SETS])})")
    if subtask_set in TABLE4_SUBTASK_SETS and model.config.num_verbs < TABLE4_NUM_VERBS:
        raise ValueError(f"subtask set {subtask_set!r} asks the verb `interact`: a controller of {TABLE4_NUM_VERBS} "
                         f"verbs runs it (hcrl train-subtask --table4), this one has {model.config.num_verbs}")
    num_envs = min(num_envs, episodes)
    per_row = math.ceil(episodes / num_envs)
    world = subtask_world(train_cfg, num_envs, seed, subtasks=subtask_set, map_sizes=map_sizes)
    generator = torch.Generator().manual_seed(seed)
    device = device_of(model)
    obs = world.reset().copy()
    prev = obs.copy()
    no_false_alarm = np.ones(num_envs, dtype=bool)
    done_count = np.zeros(num_envs, dtype=np.int64)
    results = []  # (reward, success, accurate, false alarm, missed end, verb, object, met a detour state)
    met_detour = np.zeros(num_envs, dtype=bool)
    optimal_mass: list[np.ndarray] = []   # per step [num_envs], with action_quality
    blocked_mass: list[np.ndarray] = []
    detour: list[np.ndarray] = []         # per step [num_envs] bool: detour_states
    while (done_count < per_row).any():
        verb, target = (torch.as_tensor(x) for x in world.current_subtask())
        out = model((torch.from_numpy(prev).to(device), torch.from_numpy(obs).to(device)), verb, target)
        logits = out.logits.float().cpu()
        no_false_alarm &= (out.termination_logit.cpu().numpy() < 0)     # no non-terminal state is called terminal
        if action_quality:
            probs = logits.softmax(-1).numpy()
            optimal_mass.append((probs * subtask_expert(obs, verb.numpy(), target.numpy())[1]).sum(1))
            blocked_mass.append((probs[:, FIRST_MOVE:FIRST_MOVE + 4] * blocked_moves(obs)).sum(1))
            detour.append(detour_states(obs, verb.numpy(), target.numpy()))
            met_detour |= detour[-1]
        if greedy:
            action = logits.argmax(-1).numpy()
        else:
            action = torch.multinomial(logits.softmax(-1), 1, generator=generator).squeeze(1).numpy()
        next_obs, reward, done, info = world.step(action)
        if done.any():
            rows = np.flatnonzero(done)
            final = model((torch.from_numpy(obs[rows]).to(device),
                           torch.from_numpy(info.terminal_observation[rows]).to(device)), verb[rows], target[rows])
            says_done = final.termination_logit.cpu().numpy() >= 0
            for i, r in enumerate(rows):
                if done_count[r] < per_row:
                    success = bool(info.success[r])
                    results.append((info.episode_return[r], success,
                                    no_false_alarm[r] and says_done[i] == success, not no_false_alarm[r],
                                    success and not says_done[i], int(verb[r]), int(target[r]), met_detour[r]))
                done_count[r] += 1
            no_false_alarm[rows], met_detour[rows] = True, False
        prev = np.where(done[:, None, None, None], next_obs, obs)
        obs = next_obs.copy()
    arr = np.array(results, dtype=np.float64)  # num_envs * ceil(episodes / num_envs) episodes
    summary = {"set": subtask_set, "episodes": len(arr), "reward": float(arr[:, 0].mean()),
               "success": float(arr[:, 1].mean()), "accuracy": float(arr[:, 2].mean())}
    if action_quality:
        summary["action_quality"] = _action_quality(np.concatenate(optimal_mass), np.concatenate(blocked_mass),
                                                    np.concatenate(detour), arr)
    if per_subtask:
        summary["per_subtask"] = []
        for v, o in sorted({(int(v), int(o)) for v, o in arr[:, 5:7]}):
            sub = arr[(arr[:, 5] == v) & (arr[:, 6] == o)]
            summary["per_subtask"].append({
                "subtask": subtask_name(v, o), "episodes": len(sub), "reward": float(sub[:, 0].mean()),
                "success": float(sub[:, 1].mean()), "accuracy": float(sub[:, 2].mean()),
                "false_alarm": float(sub[:, 3].mean()), "missed_end": float(sub[:, 4].mean())})
    return summary


def _action_quality(optimal: np.ndarray, blocked: np.ndarray, detour: np.ndarray, arr: np.ndarray) -> dict:
    """evaluate_subtask's "action_quality" from each step's mass on optimal and on blocked moves and whether
    it was a detour state, and its episodes `arr`."""
    return {"optimal_mass": float(optimal.mean()), "blocked_mass": float(blocked.mean()),
            "detour_share": float(detour.mean()),
            "detour_blocked_mass": float(blocked[detour].mean()) if detour.any() else 0.0,
            "other_blocked_mass": float(blocked[~detour].mean()) if not detour.all() else 0.0,
            **_success_by_detour(arr)}


def _success_by_detour(arr: np.ndarray) -> dict:
    """evaluate_subtask's episodes (success column 1, met-a-detour column 7): the share that met a detour state,
    and the success rate of those and of the others (NaN where there are none)."""
    met, success = arr[:, 7] > 0, arr[:, 1]
    return {"detour_episode_share": float(met.mean()),
            "detour_episode_success": float(success[met].mean()) if met.any() else math.nan,
            "other_episode_success": float(success[~met].mean()) if not met.all() else math.nan}


@torch.no_grad()
def termination_in_lists(model: SubtaskController, split: str = "test4", episodes: int = 300, seed: int = 0,
                         batch: int = 200) -> dict:
    """The termination signal where a meta controller relies on it: the controller runs instruction lists of
    `split` (original world) under the scripted Near-Optimal meta controller (see _ListRollout), and every
    step's beta >= 0.5 is compared with the world's oracle. Returns totals and, per subtask, "ends" (steps
    that accomplished it), "missed" (ends with beta < 0.5: a hard meta controller waits on), "false_alarms"
    (beta >= 0.5 on other steps) and "steps". A fixed number of episodes per row, as `evaluate` counts."""
    batch = min(batch, episodes)
    rollout = _ListRollout(BatchedWorld(batch, WorldConfig(split=split), seed=seed), model,
                           torch.Generator().manual_seed(seed), precision="fp32")
    quota = episode_quota(episodes, batch)
    counted = np.zeros(batch, dtype=np.int64)
    columns = ("ends", "missed", "false_alarms", "steps")
    tally = np.zeros((NUM_VERBS, NUM_OBJECTS, len(columns)), dtype=np.int64)   # [verb, object, column]
    while (counted < quota).any():
        ex = rollout.collect()
        says = (model.termination_logit((ex["prev"], ex["obs"]), ex["verb"], ex["target"]) >= 0).cpu().numpy()
        ex = {k: v.cpu() for k, v in ex.items()}
        label = ex["label"].numpy() > 0
        rows = counted < quota
        np.add.at(tally, (ex["verb"].numpy()[rows], ex["target"].numpy()[rows]),
                  np.stack([label, label & ~says, says & ~label, np.ones_like(label)], 1)[rows])
        counted += rollout.done
    count = lambda r: dict(zip(columns, (int(x) for x in r)))  # noqa: E731
    return {"split": split, "episodes": int(quota.sum()), **count(tally.sum((0, 1))),
            "per_subtask": [{"subtask": subtask_name(int(v), int(o)), **count(tally[v, o])}
                            for v, o in zip(*np.nonzero(tally[..., 3]))]}
