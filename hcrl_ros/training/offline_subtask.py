"""--controller subtask of the offline trainer (training/offline.py): the subtask controller learned from
recorded bags.

Every step t of a recorded episode gives one sample of the subtask controller: the last two observations
(s_{t-1}, s_t) (s_0 twice at t = 0, as online), the subtask arguments g_t of that step's SubtaskArguments
message, the recorded action a_t with the behaviour policy's probability mu(a_t) (and its distribution, when
the Action message carries one), and the recorded reward. By default only steps whose subtask is one of the
30 seen subtasks (Table 6) are used (--subtasks all: every recorded one), so that the unseen column of
Table 1 stays zero-shot.

Phase 1, distillation (--iterations): cross-entropy to the recorded action, or to the recorded `probabilities`
distribution where the step has one (KL(recorded || student) + const), plus alpha * the termination loss and
the analogy-making regularizer xi * L_AM, as the online trainer's Eq. 8.

Termination labels (--labels). `recomputed` (default): the world's termination oracle applied to the recorded
transitions (`events_from_observations` + `subtask_done`): label(s_{t-1}, s_t, g) = "the step s_{t-1} ->
s_t accomplished g", for g = g_t (on the policy samples) and g = g_{t-1} (the prediction the recorded
controller made, where it differs from g_t, and at the terminal observation, where no Termination message is
sent). These labels are right whatever the recorded controller predicted, so a bag of a learned controller
teaches correct terminations, not its mistakes. `recorded`: the recorded Termination messages' `terminated`
(the terminal observation has none: its recomputed label is used).

Phase 2, off-policy actor-critic (--ac-iterations): V-trace (Espeholt et al. 2018) with truncation
rho_bar = c_bar = 1 on windows of --horizon steps inside one subtask's segment of an episode. The subtask
controller's reward is the single-subtask world's: the recorded reward without the list-done bonus, plus
+1 (LIST_DONE_REWARD) on the step that accomplished the subtask; a segment ends (terminal) where the
subtask is accomplished or the episode ends, and is cut with a bootstrap V(s_t, s_{t+1}; g) where the meta
controller switched subtask. rho_t = pi(a_t) / mu(a_t) from the recorded behaviour probability (1.0 for
the deterministic experts). Loss: -rho * (r + gamma v_{t+1} - V) log pi  (advantages normalised, as online)
+ 0.5 (V - v)^2 - entropy + alpha * termination + xi * L_AM, learning rate of the online actor-critic phase.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from hcrl_ros.agents.config import SubtaskControllerConfig, SubtaskTrainingConfig
from hcrl_ros.agents.placement import device_of
from hcrl_ros.agents.subtask_controller import SubtaskController
from hcrl_ros.precision import autocast
from hcrl_ros.bags import Episode
from hcrl_ros.training.offline_core import OfflineError, OnDevice, StepDataset, vtrace_losses
from hcrl_ros.training.run_options import OfflineOptions
from hcrl_ros.training.subtask import validate
from hcrl_ros.world.objects import LIST_DONE_REWARD, NUM_ACTIONS, NUM_OBJECTS, NUM_VERBS
from hcrl_ros.world.tasks import SUBTASK_SETS
from hcrl_ros.world.world import subtask_done


class SubtaskDataset(StepDataset):
    """Steps of recorded episodes as subtask-controller samples (see the module docstring).

    Per kept step i: prev/cur/next observation indices, verb, target, action, mu (behaviour probability of
    the action), dist_index (row of `dists`, -1: none recorded), label (termination of (prev, cur, g_t)),
    reward (the subtask reward of the step), seg_end (index of the last step of its segment), seg_terminal
    (that segment ends terminally). Extra termination samples (pairs labelled for g_{t-1}): term_prev,
    term_cur, term_verb, term_obj, term_label.
    """
    FIELDS = ("prev", "cur", "next", "verb", "target", "action", "mu", "dist_index", "label", "reward", "seg_end",
              "seg_terminal", "term_prev", "term_cur", "term_verb", "term_obj", "term_label", "dists")
    DTYPES = {"mu": np.float32, "reward": np.float32, "label": bool, "seg_terminal": bool, "term_label": bool,
              "dists": np.float32}
    SHAPES = {"dists": (NUM_ACTIONS,)}

    def __init__(self, subtasks: str = "seen", labels: str = "recomputed"):
        if subtasks != "all" and subtasks not in SUBTASK_SETS:
            raise OfflineError(f"unknown subtask set {subtasks!r} (known: all, {', '.join(SUBTASK_SETS)})")
        if labels not in ("recomputed", "recorded"):
            raise OfflineError(f"labels must be 'recomputed' or 'recorded', got {labels!r}")
        super().__init__()
        self.subtasks, self.labels = subtasks, labels
        allowed = np.zeros((NUM_VERBS, NUM_OBJECTS), dtype=bool)
        for v, o in (SUBTASK_SETS["all"] if subtasks == "all" else SUBTASK_SETS[subtasks]):
            allowed[v, o] = True
        self._allowed = allowed
        self.num_dists = 0
        self.subtask_counts: dict[tuple[int, int], int] = {}

    def add(self, ep: Episode) -> None:
        T = ep.steps
        self.episodes += 1
        self.recorded_steps += T
        if T == 0:
            return
        g = ep.subtasks
        keep = self._allowed[g[:, 0], g[:, 1]]
        visited, picked, transformed = ep.events()                       # of steps t -> t+1, [T]
        done_g = subtask_done(g[:, 0], g[:, 1], visited, picked, transformed)   # step t accomplished g_t
        t = np.arange(T)
        # Termination label of the policy sample at t: did step t-1 accomplish g_t (0 at t = 0)?
        label_cur = np.zeros(T, dtype=bool)
        if T > 1:
            label_cur[1:] = subtask_done(g[1:, 0], g[1:, 1], visited[:-1], picked[:-1], transformed[:-1])
        # Extra termination samples: (s_{t-1}, s_t, g_{t-1}) for t = 1..T where g_{t-1} != g_t (or t = T).
        switch = np.ones(T, dtype=bool)                                  # index t-1 -> sample for obs t
        if T > 1:
            switch[:-1] = (g[1:] != g[:-1]).any(1)
        if self.labels == "recorded":
            rec = ep.recorded_termination_labels()                       # [T]: label of (s_t, s_{t+1}, g_t)
            extra = np.ones(T, dtype=bool)                               # every recorded prediction
            extra_label = rec
        else:
            extra, extra_label = switch, done_g
        extra &= keep
        # Segments for the actor-critic: a step ends its segment when it accomplished g_t, at the episode's
        # end, or where the subtask changes next step (cut: bootstrap).
        ends = done_g | (t == T - 1) | switch
        seg_terminal_at_end = done_g | (t == T - 1)
        seg_end_local = np.empty(T, dtype=np.int64)
        nxt = T - 1
        for i in range(T - 1, -1, -1):
            if ends[i]:
                nxt = i
            seg_end_local[i] = nxt
        reward = ep.rewards.astype(np.float32).copy()
        if ep.success:
            reward[-1] -= LIST_DONE_REWARD
        reward += LIST_DONE_REWARD * done_g
        # Index maps into the kept arrays (whole segments are kept or dropped: one subtask each).
        kept_index = np.cumsum(keep) - 1 + self.num_steps
        base = self._add_observations(ep.observations)
        p = self._parts
        k = np.flatnonzero(keep)
        p["prev"].append(base + np.maximum(k - 1, 0))
        p["cur"].append(base + k)
        p["next"].append(base + k + 1)
        p["verb"].append(g[k, 0])
        p["target"].append(g[k, 1])
        p["action"].append(ep.actions[k])
        p["mu"].append(ep.action_probability[k].astype(np.float32))
        dist_index = np.full(len(k), -1, dtype=np.int64)
        if ep.action_probabilities is not None:
            rows = ep.action_probabilities[k]
            has = ~np.isnan(rows).any(1)
            dist_index[has] = self.num_dists + np.arange(int(has.sum()))
            p["dists"].append(rows[has])
            self.num_dists += int(has.sum())
        p["dist_index"].append(dist_index)
        p["label"].append(label_cur[k] if self.labels == "recomputed" else np.zeros(len(k), dtype=bool))
        p["reward"].append(reward[k])
        p["seg_end"].append(kept_index[seg_end_local[k]])
        p["seg_terminal"].append(seg_terminal_at_end[seg_end_local[k]])
        e = np.flatnonzero(extra)                                        # sample for the pair (e, e+1)
        p["term_prev"].append(base + e)
        p["term_cur"].append(base + e + 1)
        p["term_verb"].append(g[e, 0])
        p["term_obj"].append(g[e, 1])
        p["term_label"].append(extra_label[e])
        for v, o in g[k].tolist():
            self.subtask_counts[(v, o)] = self.subtask_counts.get((v, o), 0) + 1
        self.num_steps += len(k)

    @property
    def num_term(self) -> int:
        return len(self.term_label)

    def action_distributions(self, i: np.ndarray) -> torch.Tensor:
        """float32 [len(i), 13]: the recorded distribution where there is one, else one-hot of the action."""
        wanted = F.one_hot(torch.from_numpy(self.action[i]), NUM_ACTIONS).float()
        d = self.dist_index[i]
        has = d >= 0
        if has.any():
            dist = torch.from_numpy(self.dists[d[has]]).clamp_min(0)
            wanted[torch.from_numpy(has)] = dist / dist.sum(1, keepdim=True).clamp_min(1e-12)
        return wanted


# ---------------------------------------------------------------------------------------------- subtask learner
def _pair(ds: SubtaskDataset, prev: np.ndarray, cur: np.ndarray, device: torch.device):
    return ds.observations(prev).to(device), ds.observations(cur).to(device)


class SubtaskLearner:
    """--controller subtask: the SubtaskController, distilled from the recorded actions and trained by V-trace on
    the subtask rewards of its segments (the module docstring). The interface every learner has:
    `new_dataset()`, `new_model()`, `check_model(model)`, `embeddings(model)`, `distill(...)` and
    `actor_critic(...)` -> (loss, stats, samples), `validate(...)`, `describe(dataset)`, `empty(dataset)`,
    `record(dataset)`, `lr_distill` / `lr_ac` and `checkpoint_extra`."""
    model_class = SubtaskController

    def __init__(self, options: OfflineOptions, train_cfg: SubtaskTrainingConfig | None = None):
        self.options, self.cfg = options, train_cfg or SubtaskTrainingConfig()
        self.lr_distill = options.lr or self.cfg.lr_distillation
        self.lr_ac = options.lr or self.cfg.lr_actor_critic
        self.analogy_config = self.cfg.analogy
        self.checkpoint_extra: dict = {}
        self.new_dataset()  # a bad --subtasks or --labels fails before anything is read (as a bad --init)
        self._init = SubtaskController.load(options.init) if options.init else None

    def new_dataset(self) -> SubtaskDataset:
        return SubtaskDataset(self.options.subtasks, self.options.labels)

    def new_model(self) -> SubtaskController:
        return self._init if self._init is not None else SubtaskController(SubtaskControllerConfig())

    def check_model(self, model) -> None:
        pass

    def embeddings(self, model):
        return model.embeddings()

    def describe(self, ds: SubtaskDataset) -> str:
        return (f"{ds.episodes} episodes, {ds.num_steps}/{ds.recorded_steps} steps (subtasks {ds.subtasks}: "
                f"{len(ds.subtask_counts)} distinct), {ds.num_term} extra termination samples, labels {ds.labels}")

    def empty(self, ds: SubtaskDataset) -> str:
        return (f"no usable steps in the bags ({ds.episodes} episodes read, {ds.recorded_steps} steps, none with "
                f"a subtask in set {ds.subtasks!r})")

    def record(self, ds: SubtaskDataset) -> dict:
        return {"episodes": ds.episodes, "steps": ds.num_steps, "recorded_steps": ds.recorded_steps,
                "termination_samples": ds.num_term,
                "subtasks": {f"{v},{o}": n for (v, o), n in sorted(ds.subtask_counts.items())}}

    def _termination_loss(self, model, ds, rng, term_logits, labels, extra_count):
        """BCE over the policy batch's own labels (recomputed mode) and `extra_count` extra samples."""
        t = OnDevice(device_of(model))
        total = term_logits.new_zeros(())
        count = 0
        if ds.labels == "recomputed":
            total = F.binary_cross_entropy_with_logits(term_logits, labels, reduction="sum")
            count = labels.numel()
        if extra_count and ds.num_term:
            j = rng.integers(0, ds.num_term, extra_count)
            out = model(_pair(ds, ds.term_prev[j], ds.term_cur[j], t.device),
                        t(ds.term_verb[j]), t(ds.term_obj[j]))
            total = total + F.binary_cross_entropy_with_logits(
                out.termination_logit.float(), t(ds.term_label[j]).float(), reduction="sum")
            count += extra_count
        return total / max(count, 1)

    def _extra_count(self, ds, B):
        return B if ds.labels == "recorded" else max(1, int(round(B * ds.num_term / max(ds.num_steps, 1))))

    def distill(self, model, ds: SubtaskDataset, rng, B: int):
        t = OnDevice(device_of(model))
        i = rng.integers(0, ds.num_steps, B)
        with autocast(self.options.precision):
            out = model(_pair(ds, ds.prev[i], ds.cur[i], t.device), t(ds.verb[i]), t(ds.target[i]))
            term = self._termination_loss(model, ds, rng, out.termination_logit.float(),
                                          t(ds.label[i]).float(), self._extra_count(ds, B))
        logp = torch.log_softmax(out.logits.float(), -1)
        ce = -(t.of(ds.action_distributions(i)) * logp).sum(-1).mean()   # cross-entropy (KL to the recorded + const)
        accuracy = (logp.argmax(-1) == t(ds.action[i])).float().mean()
        return (ce + self.cfg.termination_weight * term,
                {"ce": ce.item(), "termination": term.item(), "accuracy": accuracy.item()}, B)

    def actor_critic(self, model, ds: SubtaskDataset, rng, B: int, H: int, ac_iteration: int):
        t = OnDevice(device_of(model))
        starts = rng.integers(0, ds.num_steps, max(1, B // H))
        idx, mask_np, last = ds.windows(starts, H)
        flat = idx.reshape(-1)
        with autocast(self.options.precision):
            out = model(_pair(ds, ds.prev[flat], ds.cur[flat], t.device), t(ds.verb[flat]),
                        t(ds.target[flat]))
            mflat = t(mask_np.reshape(-1))
            term = self._termination_loss(model, ds, rng, out.termination_logit.float()[mflat],
                                          t(ds.label[flat]).float()[mflat], self._extra_count(ds, B))
            with torch.no_grad():
                boot = model(_pair(ds, ds.cur[last], ds.next[last], t.device), t(ds.verb[last]),
                             t(ds.target[last])).value.float()
        terminal = ds.seg_terminal[last] & (last == ds.seg_end[last])
        boot = boot * t(~terminal).float()
        shape = idx.shape
        logp_all = torch.log_softmax(out.logits.float(), -1)
        a = t(ds.action[flat])
        logp = logp_all.gather(1, a[:, None]).squeeze(1).reshape(shape)
        mu = t(ds.mu[flat]).clamp_min(1e-6).reshape(shape)
        mask = t(mask_np)
        policy_loss, value_loss, mean = vtrace_losses(
            logp, mu.log(), t(ds.reward[flat]).reshape(shape), out.value.float().reshape(shape),
            boot, mask, self.cfg.gamma, self.options.rho_bar, self.options.c_bar)
        entropy = mean(-(logp_all.exp() * logp_all).sum(-1).reshape(shape))
        accuracy = mean((logp_all.argmax(-1).reshape(shape) == a.reshape(shape)).float())
        loss = (policy_loss + value_loss - self.cfg.entropy_at(ac_iteration) * entropy
                + self.cfg.termination_weight * term)
        return loss, {"pg": policy_loss.item(), "value": value_loss.item(), "termination": term.item(),
                      "accuracy": accuracy.item()}, int(mask_np.sum())

    def validate(self, model, episodes: int, writer, iteration: int, log):
        """The 6 validation subtasks: (result, score picking best.pt, what the run's history keeps)."""
        res, score = validate(model, episodes, writer, iteration, log=log)
        return res, score, {k: res[k] for k in ("success", "accuracy", "reward")}



@torch.no_grad()
def imitation_loss(model: SubtaskController, dataset: SubtaskDataset, count: int = 2000, seed: int = 0) -> dict:
    """Cross-entropy to the recorded actions and argmax accuracy on `count` fixed samples of the dataset."""
    rng = np.random.default_rng(seed)
    i = rng.choice(dataset.num_steps, min(count, dataset.num_steps), replace=False)
    t = OnDevice(device_of(model))
    out = model(_pair(dataset, dataset.prev[i], dataset.cur[i], t.device), t(dataset.verb[i]), t(dataset.target[i]))
    logp = torch.log_softmax(out.logits.float(), -1)
    ce = float(-(t.of(dataset.action_distributions(i)) * logp).sum(-1).mean())
    acc = float((logp.argmax(-1) == t(dataset.action[i])).float().mean())
    return {"cross_entropy": ce, "accuracy": acc}


