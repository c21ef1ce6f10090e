"""The analogy-making regularizer over subtask embeddings (paper section 4.1, Eq. 1-6; appendix E.1, Eq. 10).

For an embedding phi of subtask arguments g = [verb, object], with Delta(A, B) = phi(g_A) - phi(g_B):

    L_sim  = E_{G_sim}  ||Delta(A, B) - Delta(C, D)||^2                          (Eq. 4)
    L_dis  = E_{G_dis}  max(0, tau_dis  - ||Delta(A, B) - Delta(C, D)||)^2       (Eq. 5)
    L_diff = E_{G_diff} max(0, tau_diff - ||phi(g_A) - phi(g_B)||)^2             (Eq. 6)
    L_AM   = L_sim + rho1 L_dis + rho2 L_diff,  added to the training loss as  xi * L_AM   (Eq. 10)

Which quadruples are analogies. With arguments treated as independent (the paper's main experiment),
g_A : g_B :: g_C : g_D holds when every argument either changes the same way in both pairs
(a_i = c_i and b_i = d_i) or stays fixed within each pair (a_i = b_i and c_i = d_i). The non-trivial
analogies are therefore the parallelograms over two verbs v1 != v2 and two objects o1 != o2:

    [v1, o1] : [v1, o2] :: [v2, o1] : [v2, o2]      (same object change under two verbs)
    [v1, o1] : [v2, o1] :: [v1, o2] : [v2, o2]      (same verb change on two objects)

G_sim is drawn uniformly from all such parallelograms (both forms, all orderings); G_dis from quadruples
that are not analogies, half of them "near misses" (a valid analogy with one corner replaced) and half
uniformly random; G_diff from ordered pairs of distinct subtasks. An additive embedding
phi(v, o) = V[v] + O[o] satisfies Eq. 1 exactly, and for generic V, O it is zero on exactly these
quadruples, so the regularizer has an exact optimum.

What the sampler knows. It draws from the arguments of all 45 subtasks (ALL_SUBTASKS), including the
unseen ones: it uses only which subtasks share a verb or an object, i.e. the Cartesian structure of the
argument space, which is given. It never uses experience (observations, rewards, actions) of an unseen
subtask; that is how the paper's zero-shot generalisation is meant to work (an unseen [Pick up, X] is
placed in embedding space by its analogies with seen ones).

Prior knowledge (paper section 4.1, appendix B): pass `allow(v1, v2, o1, o2) -> bool` to assert only some
parallelograms (e.g. only between objects of the same group). Disallowed parallelograms are neither pulled
together nor pushed apart.

The regularizer takes any embed function of (verb long[N], object long[N]) -> [N, E], so the meta
controller's subtask embedding can reuse it.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import numpy as np
import torch

from hcrl_ros.world.tasks import ALL_SUBTASKS

from .config import AnalogyConfig

EmbedFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
_EPS = 1e-12  # inside the square root, so that the norm's gradient at 0 is 0 rather than NaN


def is_analogy(a: Sequence[int], b: Sequence[int], c: Sequence[int], d: Sequence[int]) -> bool:
    """a : b :: c : d under independent arguments (each argument: same change in both pairs, or fixed)."""
    return all((ai == bi and ci == di) or (ai == ci and bi == di) for ai, bi, ci, di in zip(a, b, c, d))


def analogy_mask(quads: np.ndarray) -> np.ndarray:
    """Vectorised is_analogy: quads [N, 4, n_args] of arguments -> bool [N]."""
    a, b, c, d = quads[:, 0], quads[:, 1], quads[:, 2], quads[:, 3]
    return (((a == b) & (c == d)) | ((a == c) & (b == d))).all(axis=1)


class AnalogySamples(NamedTuple):
    sim: np.ndarray   # [n_sim, 4] indices into the regularizer's subtask list
    dis: np.ndarray   # [n_dis, 4]
    diff: np.ndarray  # [n_diff, 2]


def _numpy_rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, torch.Generator):
        return np.random.default_rng(int(torch.randint(0, 2 ** 62, (1,), generator=rng)))
    return np.random.default_rng(rng)  # int seed or None


class AnalogyRegularizer:
    """loss(embed_fn, rng) -> (xi * L_AM, terms). See the module docstring.

    config: AnalogyConfig (tau_dis, tau_diff, rho1, rho2, xi, sample counts). subtasks: the subtask universe
    the quadruples are drawn from (default: all 45). allow: optional filter on parallelograms.
    A sample count <= 0 in the config means "all of them" for G_sim and G_diff (exact expectations).
    """

    def __init__(self, config: AnalogyConfig | None = None,
                 subtasks: Sequence[tuple[int, int]] = ALL_SUBTASKS,
                 allow: Callable[[int, int, int, int], bool] | None = None, seed: int | None = None):
        self.config = config or AnalogyConfig()
        self.subtasks = np.asarray(subtasks, dtype=np.int64).reshape(-1, 2)   # [S, 2] (verb, object)
        index = {(int(v), int(o)): i for i, (v, o) in enumerate(self.subtasks)}
        if len(index) != len(self.subtasks):
            raise ValueError("AnalogyRegularizer: duplicate subtasks")
        verbs = sorted({v for v, _ in index})
        objs = sorted({o for _, o in index})
        sim = []
        for v1 in verbs:
            for v2 in verbs:
                for o1 in objs:
                    for o2 in objs:
                        if v1 == v2 or o1 == o2 or (allow is not None and not allow(v1, v2, o1, o2)):
                            continue
                        corners = [(v1, o1), (v1, o2), (v2, o1), (v2, o2)]
                        if not all(c in index for c in corners):
                            continue
                        a, b, c, d = (index[x] for x in corners)
                        sim.append((a, b, c, d))   # [v1,o1]:[v1,o2] :: [v2,o1]:[v2,o2]
                        sim.append((a, c, b, d))   # [v1,o1]:[v2,o1] :: [v1,o2]:[v2,o2]
        self.sim_table = np.asarray(sim, dtype=np.int64).reshape(-1, 4)
        s = len(self.subtasks)
        ii, jj = np.nonzero(~np.eye(s, dtype=bool))
        self.diff_table = np.stack([ii, jj], axis=1).astype(np.int64)          # all ordered distinct pairs
        self._rng = np.random.default_rng(seed)
        self._index_cache: dict = {}

    # ---------------------------------------------------------------- sampling
    def sample(self, rng=None) -> AnalogySamples:
        rng = self._rng if rng is None else _numpy_rng(rng)
        cfg = self.config
        return AnalogySamples(self._draw(self.sim_table, cfg.sim_samples, rng),
                              self._sample_dis(cfg.dis_samples, rng),
                              self._draw(self.diff_table, cfg.diff_samples, rng))

    @staticmethod
    def _draw(table: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        if n <= 0 or len(table) == 0:
            return table
        return table[rng.integers(0, len(table), size=n)]

    def _sample_dis(self, n: int, rng: np.random.Generator) -> np.ndarray:
        s = len(self.subtasks)
        if n <= 0 or s < 2:
            return np.zeros((0, 4), dtype=np.int64)
        n_near = int(round(n * self.config.dis_near_miss_fraction)) if len(self.sim_table) else 0
        out, need_near, need_uniform = [], n_near, n - n_near
        for _ in range(100):
            if need_near <= 0 and need_uniform <= 0:
                break
            batch = []
            if need_near > 0:
                q = self.sim_table[rng.integers(0, len(self.sim_table), size=2 * need_near)].copy()
                pos = rng.integers(0, 4, size=len(q))
                # replace one corner by a different subtask (offset 1..s-1 keeps it different)
                q[np.arange(len(q)), pos] = (q[np.arange(len(q)), pos] + rng.integers(1, s, size=len(q))) % s
                q = q[~analogy_mask(self.subtasks[q])][:need_near]
                need_near -= len(q)
                batch.append(q)
            if need_uniform > 0:
                q = rng.integers(0, s, size=(2 * need_uniform, 4))
                q = q[~analogy_mask(self.subtasks[q])][:need_uniform]
                need_uniform -= len(q)
                batch.append(q)
            out.extend(batch)
        return np.concatenate(out, axis=0).astype(np.int64) if out else np.zeros((0, 4), dtype=np.int64)

    def pretrain(self, embed_fn: EmbedFn, parameters, steps: int = 1500, lr: float = 1e-2) -> dict:
        """Fit the embedding's own parameters to the regularizer alone before any experience: it needs only
        the subtask arguments, and an embedding that already satisfies it does not keep shifting under the
        policy while training starts (with xi * L_AM ~ 15 at initialisation, distillation stalled).
        Returns the final unweighted terms."""
        optimizer = torch.optim.Adam(list(parameters), lr=lr)
        terms: dict = {}
        for _ in range(steps):
            loss, terms = self.loss(embed_fn)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        return {k: float(v) for k, v in terms.items()}

    # ---------------------------------------------------------------- losses
    def loss(self, embed_fn: EmbedFn, rng=None, device: torch.device | str | None = None,
             samples: AnalogySamples | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Sample G_sim, G_dis, G_diff, embed all subtasks once, return (xi * L_AM, terms).

        terms: detached scalars "sim", "dis", "diff", "am" (= L_AM, unweighted) and "weighted" (= xi * L_AM).
        rng: np.random.Generator, torch.Generator, int seed, or None (the regularizer's own generator).
        device: where to put the argument tensors; default: that of embed_fn's module, if it is a bound
        method of one, else CPU.
        """
        device = torch.device(device) if device is not None else _device_of(embed_fn)
        verbs, objs = self._argument_tensors(device)
        emb = embed_fn(verbs, objs)                                  # [S, E]
        return self.loss_from_embeddings(emb, samples if samples is not None else self.sample(rng))

    def loss_from_embeddings(self, emb: torch.Tensor, samples: AnalogySamples
                             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """emb [S, E]: the embedding of each subtask of self.subtasks, in order."""
        cfg = self.config
        emb = emb.float()
        zero = emb.sum() * 0.0                                       # keeps the graph when a set is empty
        idx = lambda a: torch.as_tensor(a, dtype=torch.long, device=emb.device)  # noqa: E731

        def quad_norm_sq(q):
            q = idx(q)
            r = emb[q[:, 0]] - emb[q[:, 1]] - emb[q[:, 2]] + emb[q[:, 3]]   # [N, E]
            return r.pow(2).sum(-1)                                          # [N]

        l_sim = quad_norm_sq(samples.sim).mean() if len(samples.sim) else zero
        if len(samples.dis):
            dist = torch.sqrt(quad_norm_sq(samples.dis) + _EPS)
            l_dis = torch.relu(cfg.tau_dis - dist).pow(2).mean()
        else:
            l_dis = zero
        if len(samples.diff):
            p = idx(samples.diff)
            dist = torch.sqrt((emb[p[:, 0]] - emb[p[:, 1]]).pow(2).sum(-1) + _EPS)
            l_diff = torch.relu(cfg.tau_diff - dist).pow(2).mean()
        else:
            l_diff = zero
        am = l_sim + cfg.rho1 * l_dis + cfg.rho2 * l_diff
        total = cfg.xi * am
        terms = {"sim": l_sim.detach(), "dis": l_dis.detach(), "diff": l_diff.detach(), "am": am.detach(),
                 "weighted": total.detach()}
        return total, terms

    def _argument_tensors(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        if device not in self._index_cache:
            t = torch.as_tensor(self.subtasks, dtype=torch.long, device=device)
            self._index_cache[device] = (t[:, 0].contiguous(), t[:, 1].contiguous())
        return self._index_cache[device]


def _device_of(embed_fn) -> torch.device:
    owner = getattr(embed_fn, "__self__", None)
    if isinstance(owner, torch.nn.Module):
        for p in owner.parameters():
            return p.device
    return torch.device("cpu")
