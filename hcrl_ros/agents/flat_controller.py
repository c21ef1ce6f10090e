"""The flat controller (paper section 6.1, appendix F): the meta controller's instruction memory and pointer,
but choosing primitive actions itself, with no subtask controller and no temporal abstraction.

One step, batched over B episodes:

    z      = MLP_2(r_{t-1})                                      # two hidden layers; conditions Conv1 and FC1
    h_t    = Conv1_pred - Conv2 - Pool - Conv3 - FC1_pred (x_{t-1}, x_t; z)   # the subtask controller's trunk
    l_t    = softmax(phi_shift(h_t))  over shifts {-1, 0, +1}
    p_t    = l_t * p_{t-1}                                       # shift the pointer (Eq. 7), every step,
                                                                 # stopping at the list's last instruction
    r_t    = M^T p_t                                             # read the instruction memory
    a_t    ~ pi(. | h_t, r_t)                                    # over the 13 primitive actions
    value  = baseline([p_t, memory mask, last hidden layer of pi])   # as the meta controller's

The paper pre-trains it on single instructions with r fixed to that instruction; here a one-instruction
memory is exactly that (the pointer cannot leave slot 0 and r_{t-1} starts at the first instruction).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hcrl_ros.protocol import SHIFTS
from hcrl_ros.world.objects import NUM_ACTIONS
from hcrl_ros.world.tasks import MAX_INSTRUCTIONS

from .config import ConvTrunkConfig
from .meta_controller import InstructionMemory, baseline_slots, shift_pointer
from .placement import draw
from .subtask_controller import PredictedConvTrunk, stack_observations


@dataclass(frozen=True)
class FlatControllerConfig(ConvTrunkConfig):
    """Shape of the flat controller (appendix F): the trunk fields are the subtask controller's."""
    pool_stride: int = 1                 # see ConvTrunkConfig.pool_stride
    num_actions: int = NUM_ACTIONS
    max_instructions: int = MAX_INSTRUCTIONS
    word_dim: int = 256                  # BoW word embeddings, as the meta controller's (paper)
    instruction_hidden: int = 256        # MLP with two hidden layers over r_{t-1} (paper; width ours)
    shift_hidden: int = 256              # phi_shift, as the meta controller's (paper)
    action_hidden: int = 256             # the meta controller's phi_goal, here over actions (paper)


class FlatState(NamedTuple):
    """Carried from step to step. Shapes [B, ...]."""
    pointer: torch.Tensor    # [B, L] one-hot over memory slots
    retrieved: torch.Tensor  # [B, word_dim] r_{t-1}


class FlatOutput(NamedTuple):
    shift_logits: torch.Tensor   # [B, 3] over shifts (-1, 0, +1)
    action_logits: torch.Tensor  # [B, 13]
    value: torch.Tensor          # [B]
    pointer: torch.Tensor        # [B, L] p_t (after the shift that was applied)
    read: torch.Tensor           # [B, word_dim] r_t


class FlatController(InstructionMemory, PredictedConvTrunk):
    checkpoint_kind = "flat_controller"
    config_class = FlatControllerConfig

    def __init__(self, config: FlatControllerConfig | None = None):
        super().__init__()
        self.config = cfg = config or FlatControllerConfig()
        self._init_memory(cfg.word_dim)
        # The layer norm (ours) gives the condition the scale the predicted layers are initialised for (see
        # layers.py): bag-of-words sums are ~0.2 in scale, so without it Conv1's predicted kernel starts near zero.
        self.instruction_mlp = nn.Sequential(
            nn.Linear(cfg.word_dim, cfg.instruction_hidden), nn.ReLU(),
            nn.Linear(cfg.instruction_hidden, cfg.instruction_hidden), nn.LayerNorm(cfg.instruction_hidden),
            nn.ReLU())
        self._init_trunk(cfg, cfg.instruction_hidden)
        self.shift_head = nn.Sequential(nn.Linear(cfg.fc1_units, cfg.shift_hidden), nn.ReLU(),
                                        nn.Linear(cfg.shift_hidden, len(SHIFTS)))
        self.action_hidden = nn.Sequential(nn.Linear(cfg.word_dim + cfg.fc1_units, cfg.action_hidden), nn.ReLU())
        self.action_head = nn.Linear(cfg.action_hidden, cfg.num_actions)
        self.value_head = nn.Sequential(nn.Linear(2 * cfg.max_instructions + cfg.action_hidden, 256), nn.ReLU(),
                                        nn.Linear(256, 1))
        nn.init.normal_(self.action_head.weight, std=0.01)   # near-uniform initial policy
        nn.init.zeros_(self.action_head.bias)

    def initial_state(self, memory: torch.Tensor) -> FlatState:
        """Pointer on the first instruction, r_{-1} = that instruction. memory [B, L, D]."""
        pointer = torch.zeros(memory.shape[0], memory.shape[1], device=memory.device)
        pointer[:, 0] = 1.0
        return FlatState(pointer, memory[:, 0].clone())

    def reset_rows(self, state: FlatState, rows, memory: torch.Tensor) -> FlatState:
        fresh = self.initial_state(memory[rows])
        pointer, retrieved = state.pointer.clone(), state.retrieved.clone()
        pointer[rows], retrieved[rows] = fresh.pointer, fresh.retrieved
        return FlatState(pointer, retrieved)

    def context(self, obs_pair, state: FlatState):
        """(h [B, 256], shift_logits [B, 3]) from the last two observations and r_{t-1}."""
        cfg = self.config
        x = stack_observations(obs_pair, cfg.in_channels, channels_last=True)      # [B, 36, G, G]
        x = x.to(state.retrieved.device)
        z = self.instruction_mlp(state.retrieved)                                   # [B, 256]
        h = self._trunk(x, z, cfg)                                                  # [B, 256]
        return h, self.shift_head(h)

    def read_and_act(self, h, state: FlatState, shift_index: torch.Tensor, memory, mask):
        """Apply `shift` [B] (index into SHIFTS), read, score actions: (p_t, r_t, action_logits, value).
        The pointer stops at the list's last instruction (so one instruction is never left: pre-training's
        fixed r), where Eq. 7 alone would walk it into the empty slots of the padded memory."""
        pointer = shift_pointer(state.pointer, F.one_hot(shift_index, len(SHIFTS)).float())
        last = F.one_hot((mask.sum(1).long() - 1).clamp(min=0), mask.shape[1]).float()     # [B, L]
        pointer = pointer * mask + last * (pointer * (1 - mask)).sum(1, keepdim=True)
        read = torch.einsum("bl,bld->bd", pointer, memory).float()     # float32 also under autocast: it is state
        hidden = self.action_hidden(torch.cat([read, h.to(read.dtype)], 1))
        with torch.autocast(hidden.device.type, enabled=False):    # small heads in float32
            hidden = hidden.float()
            # No gradient from the baseline into the policy's layers, as in the meta controller (see there).
            slots = baseline_slots(pointer, mask, self.config.max_instructions)
            value = self.value_head(torch.cat([slots, hidden.detach()], 1)).squeeze(1)
            return pointer, read, self.action_head(hidden), value

    def forward(self, obs_pair, state: FlatState, memory, mask, shift_index: torch.Tensor) -> FlatOutput:
        """All scores of one step with the pointer moved by the given `shift` [B]."""
        h, shift_logits = self.context(obs_pair, state)
        pointer, read, action_logits, value = self.read_and_act(h, state, shift_index, memory, mask)
        return FlatOutput(shift_logits.float(), action_logits, value, pointer, read)

    def decide(self, obs_pair, state: FlatState, memory, mask, greedy: bool = False,
               generator: torch.Generator | None = None, forced_shift: torch.Tensor | None = None):
        """Sample (or take greedily) the shift, then the action. Returns (FlatOutput, action [B], next state)."""
        h, shift_logits = self.context(obs_pair, state)
        shift_logits = shift_logits.float()
        if forced_shift is not None:
            shift_index = forced_shift
        elif greedy:
            shift_index = shift_logits.argmax(-1)
        else:
            shift_index = draw(shift_logits.softmax(-1), generator)
        pointer, read, action_logits, value = self.read_and_act(h, state, shift_index, memory, mask)
        # Actions are sampled even when `greedy` (as the subtask controller's): argmax actions of a policy
        # unsure between two moves can oscillate for ever.
        action = draw(action_logits.softmax(-1), generator)
        out = FlatOutput(shift_logits, action_logits, value, pointer, read)
        return out, shift_index, action, FlatState(pointer.detach(), read.detach())

    @classmethod
    def load(cls, path, map_location="cpu") -> "FlatController":
        from .checkpoint import load_model
        return load_model(path, cls, map_location=map_location)


class FlatAgent:
    """`act(world)` / `reset(rows)` over one batched world (the evaluation protocol of hcrl_ros.training)."""

    def __init__(self, model: FlatController, world, greedy: bool = True, seed: int = 0):
        self.model, self.world, self.greedy = model.eval(), world, greedy
        self.generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            self.memory, self.mask = model.encode_instructions(world.instructions, world.num_instructions)
        self.state = model.initial_state(self.memory)
        self.prev_obs = world.obs.copy()
        self.last_shift: torch.Tensor | None = None

    @torch.no_grad()
    def reset(self, rows) -> None:
        world, rows = self.world, np.asarray(rows, dtype=np.int64)
        self.prev_obs[rows] = world.obs[rows]
        mem, mask = self.model.encode_instructions(world.instructions[rows], world.num_instructions[rows])
        self.memory[rows], self.mask[rows] = mem, mask
        self.state = self.model.reset_rows(self.state, torch.from_numpy(rows), self.memory)

    @torch.no_grad()
    def act(self, world=None) -> np.ndarray:
        obs, device = self.world.obs, self.memory.device
        _, self.last_shift, action, self.state = self.model.decide(
            (torch.from_numpy(self.prev_obs).to(device), torch.from_numpy(obs).to(device)), self.state, self.memory,
            self.mask, greedy=self.greedy, generator=self.generator)
        self.prev_obs = obs.copy()
        return action.cpu().numpy()

    def render_text(self, row: int) -> list[str]:
        slot = int(self.state.pointer[row].argmax())
        num = int(self.world.num_instructions[row])
        text = self.world.instruction_list(row)[slot].text if slot < num else "(past the list)"
        shift_index = "" if self.last_shift is None else f"  shift {SHIFTS[int(self.last_shift[row])]:+d}"
        return [f"pointer: {slot + 1} {text}{shift}"]


__all__ = ["FlatAgent", "FlatController", "FlatControllerConfig", "FlatOutput", "FlatState"]
