"""The meta controller (paper section 5, appendix F): instruction memory, a pointer moved by location-based
addressing, a learned update decision (temporal abstraction), and the subtask arguments it communicates.

One step, batched over B episodes (Algorithm 1 hard / Algorithm 2 soft):

    joint  = MLP([r_{t-1}, phi(g_{t-1}), b_t])                   # joint embedding of the previous context
    h_t    = FC1_pred(Pool(ReLU(Conv1_pred(x_t))))                # context; Conv1 and FC1 predicted from joint
    c_t    = sigmoid(phi_update(h_t))                            # update decision
    l_t    = softmax(phi_shift(h_t))  over shifts {-1, 0, +1}
    p~_t   = l_t * p_{t-1}                                       # shift the pointer (Eq. 7)
    r~_t   = M^T p~_t                                            # read the instruction memory
    g_t    ~ pi(. | h_t, r~_t)   for both arguments (verb, object)
    hard:  c_t ~ Bernoulli; if c_t: (p_t, r_t, g_t) = (p~_t, r~_t, g_t) else keep (p_{t-1}, r_{t-1}, g_{t-1})
    soft:  p_t = c p~_t + (1 - c) p_{t-1},  r_t likewise,  g_t sampled with probability c else kept
    none:  (no temporal abstraction) c_t = 1 at every step

Sentence embeddings are bags of words (the sum of 256-d word vectors); an unknown word is an error.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hcrl_ros.protocol import SHIFTS
from hcrl_ros.world.objects import GRID_SIZE, NUM_CHANNELS, NUM_OBJECTS, NUM_VERBS, OBJECTS
from hcrl_ros.world.tasks import ALL_INSTRUCTIONS, INSTRUCTION_KINDS, KIND_TEXT, MAX_INSTRUCTIONS, NUM_KINDS

from .config import _DictMixin
from .layers import FactorizedPredictedLinear, PredictedConv2d
from .placement import draw, draw_uniform

UPDATE_SCHEMES = ("hard", "soft", "none")

# ------------------------------------------------------------------------------------------ vocabulary
VOCABULARY: tuple[str, ...] = tuple(dict.fromkeys(
    [w for text in KIND_TEXT for w in text.lower().split()] + list(OBJECTS)))
WORD_ID = {w: i for i, w in enumerate(VOCABULARY)}
MAX_WORDS = max(len(t.split()) for t in KIND_TEXT) + 1


def sentence_word_ids(text: str) -> list[int]:
    """Word ids of a sentence such as 'Pick up all milk'; an unknown word raises ValueError naming it."""
    words = text.lower().split()
    if not words:
        raise ValueError("empty sentence")
    unknown = [w for w in words if w not in WORD_ID]
    if unknown:
        raise ValueError(f"sentence {text!r}: unknown word {unknown[0]!r} (vocabulary: {', '.join(VOCABULARY)})")
    return [WORD_ID[w] for w in words]


def _instruction_word_table() -> np.ndarray:
    """[NUM_KINDS, NUM_OBJECTS, MAX_WORDS] word ids of every (kind, object) instruction, padded with -1."""
    table = np.full((NUM_KINDS, NUM_OBJECTS, MAX_WORDS), -1, dtype=np.int64)
    for k in range(NUM_KINDS):
        for o in range(NUM_OBJECTS):
            ids = sentence_word_ids(f"{KIND_TEXT[k]} {OBJECTS[o]}")
            table[k, o, : len(ids)] = ids
    return table


INSTRUCTION_WORDS = _instruction_word_table()


# ------------------------------------------------------------------------------------------ config
@dataclass(frozen=True)
class MetaControllerConfig(_DictMixin):
    """Shape of the meta controller (appendix F)."""
    update_scheme: str = "hard"          # hard (Algorithm 1), soft (Algorithm 2), none (update every step)
    obs_channels: int = NUM_CHANNELS
    grid_size: int = GRID_SIZE
    max_instructions: int = MAX_INSTRUCTIONS  # the baseline's slots (baseline_slots); the memory takes any length
    word_dim: int = 256                  # BoW word embeddings (paper)
    subtask_embedding_dim: int = 128     # phi(g) = ReLU(W1 g1 * W2 g2), as in the subtask controller
    joint_dim: int = 256                 # one-layer MLP over [r_{t-1}, phi(g_{t-1}), b_t] (paper: size not given)
    conv1_channels: int = 3              # Conv1(3x1x1) predicted from the joint embedding (paper)
    pool: int = 2                        # (paper)
    context_dim: int = 256               # FC1(256) = h_t, factorized and predicted (paper)
    fc1_factors: int = 256
    shift_hidden: int = 256              # phi_shift: MLP with one hidden layer of 256 (paper)
    goal_hidden: int = 256               # phi_goal: MLP with one hidden layer of 256 (paper)

    def __post_init__(self):
        if self.update_scheme not in UPDATE_SCHEMES:
            raise ValueError(f"update_scheme {self.update_scheme!r}: expected one of {', '.join(UPDATE_SCHEMES)}")


class MetaState(NamedTuple):
    """What the meta controller carries from step to step. Shapes [B, ...]."""
    pointer: torch.Tensor    # [B, L] distribution over memory slots (one-hot in the hard scheme)
    retrieved: torch.Tensor  # [B, word_dim] r_{t-1}
    verb: torch.Tensor       # [B] long, g_{t-1}^(1)
    target: torch.Tensor     # [B] long, g_{t-1}^(2)
    started: torch.Tensor    # [B] bool: a subtask has been chosen in this episode


class MetaOutput(NamedTuple):
    update_probability: torch.Tensor  # [B] sigma(phi_update(h))
    shift_logits: torch.Tensor   # [B, 3] over shifts (-1, 0, +1)
    verb_logits: torch.Tensor    # [B, 3]
    target_logits: torch.Tensor  # [B, 15]
    value: torch.Tensor          # [B]
    candidate_pointer: torch.Tensor  # [B, L] p~_t (with the shift that was applied)


class MetaDecision(NamedTuple):
    update: torch.Tensor     # [B] bool c_t (hard/none) or the Bernoulli draw that picked g_t (soft)
    shift_index: torch.Tensor  # [B] long index into SHIFTS (SHIFTS[shift_index] is the move)
    verb: torch.Tensor       # [B] long
    target: torch.Tensor     # [B] long


def baseline_slots(pointer: torch.Tensor, mask: torch.Tensor, slots: int) -> torch.Tensor:
    """The baseline's view [B, 2 * slots] of pointer and memory mask [B, L] over its fixed `slots` inputs: a
    shorter memory padded with empty slots, a longer one's slots from `slots` - 1 on merged into the last
    (pointer mass summed, the mask's "any"), so a list longer than any training list still gets a value."""
    L = pointer.shape[1]
    if L <= slots:
        return torch.cat([F.pad(pointer, (0, slots - L)), F.pad(mask, (0, slots - L))], 1)
    head = slots - 1
    return torch.cat([pointer[:, :head], pointer[:, head:].sum(1, keepdim=True),
                      mask[:, :head], mask[:, head:].amax(1, keepdim=True)], 1)


def shift_pointer(pointer: torch.Tensor, shift_probs: torch.Tensor) -> torch.Tensor:
    """Eq. 7: p~[i] = l(-1) p[i+1] + l(0) p[i] + l(+1) p[i-1]; mass shifted past either end stays at that
    end, so p~ remains a distribution. pointer [B, L], shift_probs [B, 3] -> [B, L]."""
    back = torch.cat([pointer[:, 1:], torch.zeros_like(pointer[:, :1])], 1)
    back[:, 0] += pointer[:, 0]
    fwd = torch.cat([torch.zeros_like(pointer[:, :1]), pointer[:, :-1]], 1)
    fwd[:, -1] += pointer[:, -1]
    return shift_probs[:, 0:1] * back + shift_probs[:, 1:2] * pointer + shift_probs[:, 2:3] * fwd


class InstructionMemory(nn.Module):
    """Bag-of-words instruction memory, shared by the meta controller and the flat controller. Subclasses
    call `_init_memory` first; `word_embedding` is the checkpoints' parameter name."""

    def _init_memory(self, word_dim: int) -> None:
        self.word_embedding = nn.Embedding(len(VOCABULARY) + 1, word_dim, padding_idx=len(VOCABULARY))
        nn.init.normal_(self.word_embedding.weight, std=0.1)
        with torch.no_grad():
            self.word_embedding.weight[len(VOCABULARY)] = 0
        self.register_buffer("instruction_words", torch.from_numpy(
            np.where(INSTRUCTION_WORDS < 0, len(VOCABULARY), INSTRUCTION_WORDS)), persistent=False)

    def encode_instructions(self, instructions: torch.Tensor, num_instructions: torch.Tensor):
        """Instruction memory from (kind, object) ids [B, L, 2] and list lengths [B] ->
        (memory [B, L, word_dim] bag-of-words sentence embeddings, mask [B, L] float: slot holds one)."""
        device = self.instruction_words.device
        instructions = torch.as_tensor(instructions, dtype=torch.long, device=device)
        L = instructions.shape[1]
        words = self.instruction_words[instructions[..., 0], instructions[..., 1]]     # [B, L, MAX_WORDS]
        memory = self.word_embedding(words).sum(2)                                    # [B, L, D]
        mask = (torch.arange(L, device=device)[None, :]
                < torch.as_tensor(num_instructions, device=device)[:, None]).float()
        return memory * mask[..., None], mask

    def embed_sentence(self, text: str) -> torch.Tensor:
        words = torch.tensor(sentence_word_ids(text), device=self.instruction_words.device)
        return self.word_embedding(words).sum(0)


class MetaController(InstructionMemory):
    checkpoint_kind = "meta_controller"
    config_class = MetaControllerConfig

    def __init__(self, config: MetaControllerConfig | None = None):
        super().__init__()
        self.config = cfg = config or MetaControllerConfig()
        self._init_memory(cfg.word_dim)
        self.verb_embedding = nn.Parameter(torch.randn(NUM_VERBS, cfg.subtask_embedding_dim))
        self.object_embedding = nn.Parameter(torch.randn(NUM_OBJECTS, cfg.subtask_embedding_dim))
        self.joint = nn.Linear(cfg.word_dim + cfg.subtask_embedding_dim + 1, cfg.joint_dim)
        pooled = cfg.grid_size // cfg.pool
        self.conv1 = PredictedConv2d(cfg.joint_dim, cfg.obs_channels, cfg.conv1_channels, 1)
        self.fc1 = FactorizedPredictedLinear(cfg.joint_dim, cfg.conv1_channels * pooled * pooled,
                                             cfg.context_dim, cfg.fc1_factors)
        self.update_head = nn.Linear(cfg.context_dim, 1)
        self.shift_head = nn.Sequential(nn.Linear(cfg.context_dim, cfg.shift_hidden), nn.ReLU(),
                                        nn.Linear(cfg.shift_hidden, len(SHIFTS)))
        self.goal_hidden = nn.Sequential(nn.Linear(cfg.word_dim + cfg.context_dim, cfg.goal_hidden), nn.ReLU())
        self.verb_head = nn.Linear(cfg.goal_hidden, NUM_VERBS)
        self.obj_head = nn.Linear(cfg.goal_hidden, NUM_OBJECTS)
        # Baseline: [p_t, presence mask over memory slots, the final hidden layer of phi_goal] (paper).
        self.value_head = nn.Sequential(nn.Linear(2 * cfg.max_instructions + cfg.goal_hidden, 256), nn.ReLU(),
                                        nn.Linear(256, 1))

    # ------------------------------------------------------------------ embeddings
    def embed(self, verb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Subtask embedding phi(g) = ReLU(W1 g1 * W2 g2), [B] x [B] -> [B, E]; the analogy regularizer's input."""
        return F.relu(self.verb_embedding[verb] * self.object_embedding[target])

    def initial_state(self, batch: int, slots: int | None = None) -> MetaState:
        """Pointer on the first of `slots` memory slots (the instruction memory's width; default
        config.max_instructions)."""
        cfg, device = self.config, self.verb_embedding.device
        pointer = torch.zeros(batch, slots or cfg.max_instructions, device=device)
        pointer[:, 0] = 1.0
        return MetaState(pointer, torch.zeros(batch, cfg.word_dim, device=device),
                         torch.zeros(batch, dtype=torch.long, device=device),
                         torch.zeros(batch, dtype=torch.long, device=device),
                         torch.zeros(batch, dtype=torch.bool, device=device))

    # ------------------------------------------------------------------ one step
    def context(self, obs, termination, state: MetaState):
        """h_t and the two decisions computed from it: (h [B, 256], update_probability [B], shift_logits [B, 3]).
        obs [B, 18, G, G]; termination b_t [B] (0/1)."""
        device = self.verb_embedding.device
        x = torch.as_tensor(obs, device=device).float()
        prev_g = self.embed(state.verb, state.target) * state.started[:, None].float()
        b = torch.as_tensor(termination, device=device).float()[:, None]
        joint = F.relu(self.joint(torch.cat([state.retrieved, prev_g, b], 1)))
        h = F.relu(self.conv1(x, joint))                                   # [B, 3, G, G]
        h = F.max_pool2d(h, self.config.pool).flatten(1)                   # [B, 75]
        h = F.relu(self.fc1(h, joint))                                     # [B, 256] context h_t
        return h, torch.sigmoid(self.update_head(h)).squeeze(1), self.shift_head(h)

    def read_and_choose(self, h, state: MetaState, shift_probs, memory, mask):
        """Shift the pointer, read the memory, score subtask arguments and the baseline:
        (p~ [B, L], r~ [B, D], verb_logits [B, 3], target_logits [B, 15], value [B])."""
        candidate = shift_pointer(state.pointer, shift_probs)              # p~_t
        read = torch.einsum("bl,bld->bd", candidate, memory)               # r~_t
        goal = self.goal_hidden(torch.cat([read, h], 1))
        # The baseline does not back-propagate into phi_goal (ours): an untrained baseline's gradient otherwise
        # wrecks the imitated policy when actor-critic starts (docs/experiments.md §4.5).
        slots = baseline_slots(candidate, mask, self.config.max_instructions)
        value = self.value_head(torch.cat([slots, goal.detach()], 1)).squeeze(1)
        return candidate, read, self.verb_head(goal), self.obj_head(goal), value

    def forward(self, obs, termination, state: MetaState, memory, mask, shift_index=None) -> MetaOutput:
        """All scores of one step. `shift` [B] (index into SHIFTS) forms p~ in the hard scheme; without it
        (and always in the soft scheme) p~ = l * p with the predicted shift distribution."""
        h, update_probability, shift_logits = self.context(obs, termination, state)
        probs = shift_logits.softmax(-1)
        if shift_index is not None and self.config.update_scheme != "soft":
            probs = F.one_hot(shift_index, len(SHIFTS)).float()
        candidate, _, verb_logits, target_logits, value = self.read_and_choose(h, state, probs, memory, mask)
        return MetaOutput(update_probability, shift_logits, verb_logits, target_logits, value, candidate)

    def decide(self, obs, termination, state: MetaState, memory, mask, greedy: bool = False,
               generator: torch.Generator | None = None, forced: MetaDecision | None = None):
        """Sample (or take greedily, or take `forced`) the step's decisions and the next state.
        Returns (MetaOutput, MetaDecision, next MetaState). The first step of an episode always updates."""
        scheme = self.config.update_scheme
        B = len(state.verb)
        h, update_probability, shift_logits = self.context(obs, termination, state)
        shift_dist = shift_logits.softmax(-1)
        if forced is not None:
            shift_index = forced.shift_index
        elif greedy:
            shift_index = shift_logits.argmax(-1)
        else:
            shift_index = draw(shift_dist, generator)
        probs = shift_dist if scheme == "soft" else F.one_hot(shift_index, len(SHIFTS)).float()
        candidate, read, verb_logits, target_logits, value = self.read_and_choose(h, state, probs, memory, mask)
        out = MetaOutput(update_probability, shift_logits, verb_logits, target_logits, value, candidate)
        if forced is not None:
            update, verb, target = forced.update, forced.verb, forced.target
        else:
            if scheme == "none":
                update = torch.ones(B, dtype=torch.bool, device=update_probability.device)
            elif greedy:
                update = update_probability >= 0.5
            else:
                update = draw_uniform(B, generator, update_probability.device) < update_probability
            if greedy:
                verb, target = verb_logits.argmax(-1), target_logits.argmax(-1)
            else:
                verb = draw(verb_logits.softmax(-1), generator)
                target = draw(target_logits.softmax(-1), generator)
        update = update | ~state.started
        if scheme == "soft":
            c = update_probability[:, None]
            pointer = c * candidate + (1 - c) * state.pointer
            retrieved = c * read + (1 - c) * state.retrieved
        else:
            u = update[:, None].float()
            pointer = u * candidate + (1 - u) * state.pointer
            retrieved = u * read + (1 - u) * state.retrieved
        verb = torch.where(update, verb, state.verb)
        target = torch.where(update, target, state.target)
        nxt = MetaState(pointer.detach(), retrieved.detach(), verb, target,
                        torch.ones(B, dtype=torch.bool, device=update.device))
        return out, MetaDecision(update, shift_index, verb, target), nxt

    def reset_rows(self, state: MetaState, rows: torch.Tensor) -> MetaState:
        """Start new episodes in `rows` (bool [B] or indices)."""
        fresh = self.initial_state(len(state.verb), state.pointer.shape[1])
        pick = torch.zeros(len(state.verb), dtype=torch.bool, device=state.verb.device)
        pick[torch.as_tensor(rows, device=pick.device)] = True
        return MetaState(*(torch.where(pick.view(-1, *([1] * (a.dim() - 1))), f, a) for a, f in zip(state, fresh)))

    @classmethod
    def load(cls, path, map_location="cpu") -> "MetaController":
        from .checkpoint import load_model
        return load_model(path, cls, map_location=map_location)


__all__ = ["ALL_INSTRUCTIONS", "INSTRUCTION_KINDS", "InstructionMemory", "MetaController", "MetaControllerConfig",
           "MetaDecision", "MetaOutput", "MetaState", "SHIFTS", "UPDATE_SCHEMES", "VOCABULARY", "baseline_slots",
           "sentence_word_ids", "shift_pointer"]
