"""What the offline trainer's learners (offline_subtask.py, offline_meta.py) share: packing recorded steps
(StepDataset: observations bit-packed, 225 bytes each, stored once per episode; per-step index arrays; windows
inside a segment), streaming bags into a dataset (read_dataset: episodes rebuilt exactly from the bags by
`hcrl_ros.bags.EpisodeReader`, broken ones skipped and counted by reason), and V-trace with its losses (vtrace,
vtrace_losses). The run itself is training/offline.py.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from hcrl_ros.bags import EpisodeReader, EpisodeReport
from hcrl_ros.world.objects import GRID_SIZE, NUM_CHANNELS

_OBS_BITS = NUM_CHANNELS * GRID_SIZE * GRID_SIZE  # 1800 binary cells -> 225 bytes packed
_OBS_SHAPE = (NUM_CHANNELS, GRID_SIZE, GRID_SIZE)


class OfflineError(RuntimeError):
    """A bag set or option the offline trainer cannot train from (the message says why)."""



# ---------------------------------------------------------------------------------------------- dataset
class StepDataset:
    """Recorded steps packed for training, built by `add(episode)` for each episode then `finalize()`:
    `obs` uint8 [N_obs, 225] (np.packbits of the 18x10x10 grids, each stored once), and one array per name
    of FIELDS (DTYPES: its dtype, int64 by default; SHAPES: the trailing shape of an empty one). A subclass
    appends each episode's parts to `self._parts[name]`; `seg_end` (index of the last step of a step's
    segment) is what `windows` keeps a window inside."""
    FIELDS: tuple[str, ...] = ()
    DTYPES: dict = {}
    SHAPES: dict = {}

    def __init__(self):
        self._parts: dict[str, list] = {k: [] for k in ("obs",) + self.FIELDS}
        self.num_obs = self.num_steps = 0
        self.episodes = 0
        self.recorded_steps = 0       # steps read (kept or not)

    def _add_observations(self, observations: np.ndarray) -> int:
        """Pack an episode's observations [n, 18, 10, 10]; returns the index of the first."""
        base = self.num_obs
        self._parts["obs"].append(np.packbits(observations.reshape(len(observations), -1), axis=1))
        self.num_obs += len(observations)
        return base

    def finalize(self):
        dtypes = {"obs": np.uint8, **self.DTYPES}
        shapes = {"obs": (_OBS_BITS // 8,), **self.SHAPES}
        for name, parts in self._parts.items():
            dt = dtypes.get(name, np.int64)
            arr = np.concatenate(parts).astype(dt, copy=False) if parts else np.zeros((0, *shapes.get(name, ())), dt)
            setattr(self, name, arr)
        self._parts = {}
        return self

    @classmethod
    def from_episodes(cls, episodes, *args, **kwargs):
        ds = cls(*args, **kwargs)
        for ep in episodes:
            ds.add(ep)
        return ds.finalize()

    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("obs",) + self.FIELDS)

    def observations(self, index: np.ndarray) -> torch.Tensor:
        """uint8 [len(index), 18, 10, 10] of observation indices."""
        bits = np.unpackbits(self.obs[index], axis=1, count=_OBS_BITS)
        return torch.from_numpy(bits.reshape(len(index), *_OBS_SHAPE))

    def windows(self, starts: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Windows of up to `horizon` steps from each start, inside its segment: (index [H, B] (clipped),
        mask [H, B] bool, last [B] index of each window's last step)."""
        offs = np.arange(horizon)[:, None]
        end = self.seg_end[starts]
        idx = starts[None, :] + offs
        mask = idx <= end[None, :]
        last = np.minimum(starts + horizon - 1, end)
        return np.minimum(idx, last[None, :]), mask, last



class OnDevice:
    """A batch's arrays as tensors on the model's device: `t(array)` (torch.from_numpy, then one copy there; none
    on the CPU) and `t.of(tensor)`."""

    def __init__(self, device: torch.device):
        self.device = device

    def __call__(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)

    def of(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor.to(self.device)


def read_dataset(bags, dataset: StepDataset, max_episodes: int | None = None, on_damage: str = "warn",
                 progress_every: float = 0.0) -> tuple[StepDataset, EpisodeReport]:
    """Stream the bags' episodes into `dataset` (finalized); with progress_every > 0, a status line that often (s)."""
    reader = EpisodeReader(bags, max_episodes=max_episodes, on_damage=on_damage)
    started = last = time.time()
    for ep in reader:
        dataset.add(ep)
        now = time.time()
        if progress_every > 0 and now - last >= progress_every:
            last = now
            r = reader.report
            print(f"[offline] reading: {r.episodes} episodes, {r.steps} steps, {r.skipped_total} skipped, "
                  f"{r.messages / max(now - started, 1e-9):.0f} msg/s", flush=True)
    return dataset.finalize(), reader.report



# ---------------------------------------------------------------------------------------------- V-trace
def vtrace(log_rho: torch.Tensor, reward: torch.Tensor, value: torch.Tensor, bootstrap: torch.Tensor,
           mask: torch.Tensor, gamma: float, rho_bar: float = 1.0, c_bar: float = 1.0):
    """V-trace targets and policy-gradient advantages over windows: [T, B] tensors, each column a window
    whose valid steps (mask) are a prefix; bootstrap [B]: the value of the state after the last valid step
    (0 where the window ended terminally). Returns (vs [T, B], pg_advantage [T, B]), zero where not valid.

        rho_t = min(rho_bar, pi/mu), c_t = min(c_bar, pi/mu)
        vs_t = V_t + sum_{k>=t} gamma^{k-t} (prod_{i<k} c_i) rho_k (r_k + gamma V_{k+1} - V_k)
        A_t  = rho_t (r_t + gamma vs_{t+1} - V_t)

    With pi = mu (rho = c = 1) vs is the n-step return to the window's end: `gae` with lambda = 1."""
    mask = mask.float()
    ratio = log_rho.exp()
    rho, c = ratio.clamp(max=rho_bar), ratio.clamp(max=c_bar)
    T = reward.shape[0]
    next_valid = torch.cat([mask[1:], torch.zeros_like(mask[:1])])
    next_value = torch.where(next_valid > 0, torch.cat([value[1:], value[-1:]]), bootstrap[None, :].expand_as(value))
    delta = rho * (reward + gamma * next_value - value) * mask
    acc = torch.zeros_like(bootstrap)
    diff = torch.zeros_like(value)
    for t in reversed(range(T)):
        acc = delta[t] + gamma * c[t] * next_valid[t] * acc
        diff[t] = acc
    vs = value + diff
    vs_next = torch.where(next_valid > 0, torch.cat([vs[1:], vs[-1:]]), bootstrap[None, :].expand_as(vs))
    pg = rho * (reward + gamma * vs_next - value)
    return vs * mask, pg * mask


def vtrace_losses(logp: torch.Tensor, log_mu: torch.Tensor, reward: torch.Tensor, value: torch.Tensor,
                  bootstrap: torch.Tensor, mask: torch.Tensor, gamma: float, rho_bar: float, c_bar: float):
    """The actor-critic terms on windows ([T, B] tensors; logp: log pi of the recorded decisions, with its
    gradient; value: V with its gradient): -rho * A log pi with the V-trace advantages normalised (as online),
    and 0.5 (V - vs)^2, each averaged over the valid steps. Returns (policy loss, value loss, mean) where
    mean(x [T, B]) averages any other term over the same steps."""
    vs, adv = vtrace(logp.detach() - log_mu, reward, value.detach(), bootstrap, mask, gamma, rho_bar, c_bar)
    m = mask.float()
    n = m.sum().clamp_min(1.0)

    def mean(x):
        return (x * m).sum() / n

    adv_mean = mean(adv)
    adv_n = (adv - adv_mean) / (mean((adv - adv_mean).pow(2)).sqrt() + 1e-8) * m
    return -mean(logp * adv_n), 0.5 * mean((value - vs).pow(2)), mean


