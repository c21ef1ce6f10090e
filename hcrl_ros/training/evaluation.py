"""Batched evaluation of agents on the instruction-list world (`hcrl eval`; docs/design.md §5).

    result = evaluate("near-optimal", split="test1", episodes=2000, seed=0)            # a registered agent
    result = evaluate(my_agent, split="train", episodes=500, seed=1, forgiving=True)  # anything with act()
    result.reward, result.success, result.steps, result.instructions_completed, result.by_num_instructions()

An agent is anything with `act(world) -> actions [B]` (the batched world's current state is the agent's
input: `world.obs`, `world.current_kind_and_object()`, ...). Recurrent agents also define `reset(rows)`, called
with every row index right after the world's first reset and, after each step, with the rows whose
episode ended (the world has already started their next episode, so `world.obs[rows]` is its first frame).

Which episodes count (unbiased and deterministic): the B = min(episodes, max_batch) rows of the world each
have a fixed quota of episodes (episodes // B, plus one for the first episodes % B rows) and the first
`quota` episodes each row finishes are the ones counted, whatever their length; a row past its quota keeps
running (its episodes are ignored) until every row is done. Counting the first N episodes to finish would
favour short ones. Results are stored in (row, index-in-row) order, so a fixed (seed, episodes, max_batch)
gives the same numbers every run; the world and the agent draw from two streams of one SeedSequence(seed).

Learned agents plug in through `register_agent(name, build, ...)`; `build(world, seed, checkpoint, **options)`
returns the agent, and may be given as a 'module:function' string so that registering imports nothing heavy.
A learned agent's builder takes `device` (where its networks run: `hcrl eval --device`).
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from ..world.experts import blocked_moves
from ..world.objects import (
    ENEMY, ENEMY_TRANSFORM_REWARD, FIRST_MOVE, LIST_DONE_REWARD, STEP_PENALTY, WATER_PENALTY,
)
from ..world.tasks import SPLITS, get_split
from ..world.world import BatchedWorld, WorldConfig
from . import paper_results

DEFAULT_MAX_BATCH = 1000


# ------------------------------------------------------------------------------------------ agents
@runtime_checkable
class Agent(Protocol):
    """What `evaluate` drives. `reset` is optional (see the module docstring)."""

    def act(self, world: BatchedWorld) -> np.ndarray:
        """Actions [world.num_envs] (ints in 0..12) for the world's current state."""
        ...


def reset_agent(agent, rows: np.ndarray) -> None:
    """Call `agent.reset(rows)` if the agent has one (recurrent state of episodes that restarted)."""
    fn = getattr(agent, "reset", None)
    if fn is not None:
        fn(rows)


@dataclass(frozen=True)
class AgentSpec:
    name: str
    build: Callable[..., Agent] | str  # build(world, seed, checkpoint, **options) or 'module:function'
    help: str = ""
    paper_row: str | None = None       # Table 2 row to print beside ours
    needs_checkpoint: bool = False

    def builder(self) -> Callable[..., Agent]:
        if callable(self.build):
            return self.build
        module, _, attr = self.build.partition(":")
        return getattr(importlib.import_module(module), attr)


_AGENTS: dict[str, AgentSpec] = {}


def register_agent(name: str, build: Callable[..., Agent] | str, help: str = "", paper_row: str | None = None,
                   needs_checkpoint: bool = False) -> None:
    """Make `name` usable in `evaluate(name, ...)` and `hcrl eval --agent name`."""
    _AGENTS[name] = AgentSpec(name, build, help, paper_row, needs_checkpoint)


def agent_names() -> tuple[str, ...]:
    return tuple(_AGENTS)


def agent_spec(name: str) -> AgentSpec:
    try:
        return _AGENTS[name]
    except KeyError:
        raise ValueError(f"unknown agent {name!r} (known: {', '.join(_AGENTS)})") from None


def make_agent(name: str, world: BatchedWorld, seed: int = 0, checkpoint: str | None = None, **options) -> Agent:
    spec = agent_spec(name)
    if spec.needs_checkpoint and checkpoint is None:
        raise ValueError(f"agent {name!r} needs --checkpoint")
    if not spec.needs_checkpoint and checkpoint is not None:
        raise ValueError(f"agent {name!r} takes no checkpoint")
    return spec.builder()(world, seed, checkpoint, **options)


def _expert_builder(expert: str):
    def build(world, seed, checkpoint=None, **options):
        from ..world.experts import ExpertAgent
        return ExpertAgent(expert, seed=seed, **options)
    return build


register_agent("random", _expert_builder("random"), "uniformly random primitive actions")
register_agent("shortest-path", _expert_builder("shortest-path"),
               "executes each instruction on a shortest path, ignores enemies", paper_row="Shortest Path")
register_agent("near-optimal", _expert_builder("near-optimal"),
               "shortest path, and transforms enemies that come close", paper_row="Near-Optimal")
# Learned agents, with --checkpoint (lazy 'module:function' strings keep `hcrl eval --agent near-optimal`
# torch-free).
register_agent("hierarchical", "hcrl_ros.training.meta:build_hierarchical_agent",
               "meta controller (checkpoint) communicating with its subtask controller",
               paper_row="Hierarchical-TA-Analogy", needs_checkpoint=True)
register_agent("near-optimal-meta", "hcrl_ros.training.meta:build_scripted_meta_agent",
               "the Near-Optimal expert's subtask choice (true instruction pointer) over a learned subtask "
               "controller (checkpoint): a learned meta controller's ceiling over it", needs_checkpoint=True)
register_agent("flat", "hcrl_ros.training.flat:build_flat_agent",
               "flat controller (checkpoint): instruction memory, primitive actions, no subtask controller",
               paper_row="Flat", needs_checkpoint=True)


# ------------------------------------------------------------------------------------------ results
def _summary(returns, success, steps, completed, lengths) -> dict[str, float]:
    n = len(returns)
    return {
        "episodes": int(n),
        "reward": float(returns.mean()) if n else math.nan,
        "reward_sem": float(returns.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
        "success": float(success.mean()) if n else math.nan,
        "steps": float(steps.mean()) if n else math.nan,
        "instructions_completed": float(completed.mean()) if n else math.nan,
        "num_instructions": float(lengths.mean()) if n else math.nan,
    }


@dataclass
class EvalResult:
    """Figures over exactly `episodes` episodes, plus the per-episode arrays (slot order: row, index)."""
    agent: str
    split: str
    world: str                      # 'original' or 'forgiving'
    episodes: int
    seed: int
    batch_size: int
    num_instructions: tuple[int, ...] | None  # lengths drawn (None: the split's maximum, Table 8)
    max_steps: int
    wall_s: float
    env_steps: int                  # world steps taken, counted episodes or not (B per step call)
    returns: np.ndarray = field(repr=False)
    successes: np.ndarray = field(repr=False)
    episode_steps: np.ndarray = field(repr=False)
    completed: np.ndarray = field(repr=False)
    lengths: np.ndarray = field(repr=False)
    water_steps: np.ndarray = field(repr=False)          # steps onto water, per episode
    enemies_transformed: np.ndarray = field(repr=False)  # per episode
    blocked_steps: np.ndarray = field(repr=False)        # moves into a block or off the grid, per episode
    paper: paper_results.Cell | None = None
    paper_row: str | None = None

    def __post_init__(self):
        self._summary = _summary(self.returns, self.successes, self.episode_steps, self.completed, self.lengths)

    reward = property(lambda self: self._summary["reward"])
    reward_sem = property(lambda self: self._summary["reward_sem"])
    success = property(lambda self: self._summary["success"])
    steps = property(lambda self: self._summary["steps"])
    instructions_completed = property(lambda self: self._summary["instructions_completed"])
    mean_num_instructions = property(lambda self: self._summary["num_instructions"])

    def by_num_instructions(self) -> dict[int, dict[str, float]]:
        """Figure 4's breakdown: the summary of the episodes of each list length."""
        out = {}
        for k in np.unique(self.lengths):
            m = self.lengths == k
            out[int(k)] = _summary(self.returns[m], self.successes[m], self.episode_steps[m], self.completed[m],
                                   self.lengths[m])
        return out

    def reward_parts(self) -> dict[str, float]:
        """The mean reward as the world's rules add it up: the step penalty, the water penalty, the enemies'
        reward and the list's (they sum to `reward`)."""
        return {"steps": STEP_PENALTY * float(self.episode_steps.mean()),
                "water": WATER_PENALTY * float(self.water_steps.mean()),
                "enemies": ENEMY_TRANSFORM_REWARD * float(self.enemies_transformed.mean()),
                "lists_done": LIST_DONE_REWARD * float(self.successes.mean()),
                "water_steps": float(self.water_steps.mean()),
                "enemies_transformed": float(self.enemies_transformed.mean()),
                "blocked_steps": float(self.blocked_steps.mean())}

    def as_dict(self, breakdown: bool | None = None) -> dict[str, Any]:
        """JSON-ready figures. `breakdown` (default: when lengths vary) adds `by_num_instructions`."""
        d = {
            "agent": self.agent, "split": self.split, "world": self.world, "episodes": self.episodes,
            "seed": self.seed, "batch_size": self.batch_size,
            "num_instructions": list(self.num_instructions) if self.num_instructions else None,
            "max_steps": self.max_steps,
            "reward": self.reward, "reward_sem": self.reward_sem, "success": self.success, "steps": self.steps,
            "instructions_completed": self.instructions_completed,
            "mean_num_instructions": self.mean_num_instructions,
            "wall_s": round(self.wall_s, 3), "env_steps": self.env_steps,
            "env_steps_per_s": round(self.env_steps / self.wall_s, 1) if self.wall_s > 0 else None,
            "paper_row": self.paper_row,
            "paper": self.paper.as_dict() if self.paper is not None else None,
            "reward_parts": self.reward_parts(),
        }
        if breakdown or (breakdown is None and len(np.unique(self.lengths)) > 1):
            d["by_num_instructions"] = {str(k): v for k, v in self.by_num_instructions().items()}
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


# ------------------------------------------------------------------------------------------ progress
class _Progress:
    """tqdm on a terminal; otherwise one status line on stderr every `every_s` seconds."""

    def __init__(self, total: int, label: str, enabled: bool, every_s: float = 10.0):
        self.total, self.label, self.enabled, self.every_s = total, label, enabled, every_s
        self.done = 0
        self.bar = None
        self.start = self.last = time.perf_counter()
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=label, unit="ep", file=sys.stderr, leave=False, dynamic_ncols=True)

    def update(self, n: int):
        if not self.enabled or n == 0:
            return
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            return
        now = time.perf_counter()
        if now - self.last >= self.every_s:
            self.last = now
            print(f"{self.label}: {self.done}/{self.total} episodes, {now - self.start:.0f} s", file=sys.stderr,
                  flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------------------------------ evaluate
def _lengths(num_instructions) -> tuple[int, ...] | None:
    if num_instructions is None:
        return None
    if isinstance(num_instructions, (int, np.integer)):
        return (int(num_instructions),)
    return tuple(int(k) for k in num_instructions)


def episode_quota(episodes: int, rows: int) -> np.ndarray:
    """Episodes each of `rows` batch rows counts [rows] (module docstring): `episodes` in all, no bias to
    short episodes."""
    quota = np.full(rows, episodes // rows, dtype=np.int64)
    quota[: episodes % rows] += 1
    return quota


def _ready_agent(agent, world: BatchedWorld, agent_seed: int, checkpoint, agent_name, agent_options):
    """(agent, its name, its paper row) for evaluate's `agent` (a registered name, an agent, or a factory), on
    `world`, which it resets."""
    if isinstance(agent, str):
        name = agent_name or agent
        paper_row = agent_spec(agent).paper_row
        world.reset()
        return make_agent(agent, world, agent_seed, checkpoint, **(agent_options or {})), name, paper_row
    name = agent_name or getattr(agent, "name", type(agent).__name__)
    paper_row = paper_results.AGENT_ROWS.get(name)
    world.reset()
    if not isinstance(agent, Agent) and callable(agent):
        agent = agent(world, agent_seed)
    return agent, name, paper_row


class _Tally:
    """An evaluation's per-episode figures, filled as episodes end: row k's `quota[k]` episodes in order, at
    `offset[k]` on, and the running counts of the episode each row is in."""

    def __init__(self, episodes: int, quota: np.ndarray):
        B = len(quota)
        self.quota, self.offset = quota, np.concatenate([[0], np.cumsum(quota)[:-1]])
        self.count = np.zeros(B, dtype=np.int64)
        self.returns = np.zeros(episodes)
        self.successes = np.zeros(episodes, dtype=bool)
        self.steps, self.completed, self.num, self.water, self.enemies, self.blocked = (
            np.zeros(episodes, dtype=np.int64) for _ in range(6))
        self.row_water, self.row_enemies, self.row_blocked = (np.zeros(B, dtype=np.int64) for _ in range(3))

    def running(self) -> bool:
        return bool((self.count < self.quota).any())

    def before_step(self, obs: np.ndarray, actions, rows: np.ndarray) -> None:
        move = np.asarray(actions, dtype=np.int64) - FIRST_MOVE        # [B] the four moves are 0-3
        is_move = (move >= 0) & (move < 4)
        self.row_blocked += is_move & blocked_moves(obs)[rows, np.where(is_move, move, 0)]  # a wasted step

    def after_step(self, reward, done, info) -> tuple[np.ndarray | None, int]:
        """(the rows whose episode ended, or None; how many ended episodes were within their row's quota)."""
        # the step's reward less its other parts is the water penalty's (docs/design.md §3)
        enemy = info.transformed == ENEMY
        rest = reward - STEP_PENALTY - ENEMY_TRANSFORM_REWARD * enemy - LIST_DONE_REWARD * (done & info.success)
        self.row_water += np.rint(rest / WATER_PENALTY).astype(np.int64)
        self.row_enemies += enemy
        if not done.any():
            return None, 0
        ended = np.flatnonzero(done)
        d = ended[self.count[ended] < self.quota[ended]]
        slot = self.offset[d] + self.count[d]
        self.water[slot], self.enemies[slot], self.blocked[slot] = self.row_water[d], self.row_enemies[d], \
            self.row_blocked[d]
        self.row_water[ended] = self.row_enemies[ended] = self.row_blocked[ended] = 0
        self.returns[slot] = info.episode_return[d]
        self.successes[slot] = info.success[d]
        self.steps[slot] = info.steps[d]
        self.completed[slot] = info.instructions_completed[d]
        self.num[slot] = info.num_instructions[d]
        self.count[d] += 1
        return ended, len(d)


def evaluate(agent: Agent | str | Callable[..., Agent], split: str = "test1", episodes: int = 1000, seed: int = 0,
             *, forgiving: bool = False, num_instructions: int | Sequence[int] | None = None,
             max_batch: int = DEFAULT_MAX_BATCH, config: WorldConfig | None = None, checkpoint: str | None = None,
             agent_name: str | None = None, progress: bool = False, agent_options: dict | None = None) -> EvalResult:
    """Run `episodes` episodes of `split` and summarise them (see the module docstring for which count).

    agent: a registered name, an agent object, or a factory `factory(world, seed) -> agent`.
    num_instructions: list length, or lengths drawn uniformly (default: the split's maximum, as in Table 2).
    config: a full WorldConfig instead of (split, forgiving, num_instructions) (then no paper figure is shown).
    agent_options: keyword arguments for a registered agent's builder (e.g. `subtask_checkpoint`).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    lengths = _lengths(num_instructions)
    if config is None:
        config = WorldConfig(split=split, num_instructions=lengths, forgiving=forgiving)
        custom = False
    else:
        split, forgiving, lengths, custom = config.split, config.forgiving, config.num_instructions, True
    world_name = "forgiving" if forgiving else "original"
    world_seed, agent_seed = (int(s) for s in np.random.SeedSequence(seed).generate_state(2))

    B = min(episodes, max_batch)
    world = BatchedWorld(B, config, seed=world_seed)
    agent, name, paper_row = _ready_agent(agent, world, agent_seed, checkpoint, agent_name, agent_options)
    rows = np.arange(B)
    reset_agent(agent, rows)

    tally = _Tally(episodes, episode_quota(episodes, B))
    bar = _Progress(episodes, f"eval {name} {split} ({world_name})", progress)
    start = time.perf_counter()
    calls = 0
    try:
        while tally.running():
            actions = agent.act(world)
            tally.before_step(world.obs, actions, rows)
            _, reward, done, info = world.step(actions)
            calls += 1
            ended, recorded = tally.after_step(reward, done, info)
            if ended is not None:
                bar.update(recorded)
                reset_agent(agent, ended)
    finally:
        bar.close()
    wall = time.perf_counter() - start

    paper = None
    if paper_row is not None and not custom:
        default_length = get_split(split).max_instructions
        if lengths is None or lengths == (default_length,):
            paper = paper_results.table2(paper_row, world_name, split)
    return EvalResult(agent=name, split=split, world=world_name, episodes=episodes, seed=seed, batch_size=B,
                      num_instructions=lengths, max_steps=world.max_steps, wall_s=wall, env_steps=calls * B,
                      returns=tally.returns, successes=tally.successes, episode_steps=tally.steps,
                      completed=tally.completed, lengths=tally.num, water_steps=tally.water,
                      enemies_transformed=tally.enemies, blocked_steps=tally.blocked, paper=paper,
                      paper_row=paper_row)


# ------------------------------------------------------------------------------------------ command line
def quick_check(factory: Callable[..., Agent], split: str = "train", episodes: int = 500, seed: int = 0,
                forgiving: bool = False, num_instructions: int | None = None) -> dict[str, float]:
    """A trainer's periodic check: `evaluate(factory, ...)` without progress output, as a small dict
    (reward, success, steps, instructions_completed) for its log and best.pt's record."""
    res = evaluate(factory, split=split, episodes=episodes, seed=seed, forgiving=forgiving,
                   num_instructions=num_instructions, progress=False)
    return {"reward": res.reward, "success": res.success, "steps": res.steps,
            "instructions_completed": res.instructions_completed}


def parse_num_instructions(text: str | None) -> tuple[int, ...] | None:
    """'20' -> (20,); '1-4' -> (1, 2, 3, 4); '5,10,20' -> (5, 10, 20)."""
    if text is None:
        return None
    out: list[int] = []
    try:
        for part in str(text).split(","):
            a, sep, b = part.strip().partition("-")
            out.extend(range(int(a), int(b) + 1) if sep else [int(a)])
    except ValueError:
        raise ValueError(f"--num-instructions {text!r}: expected K, A-B or a comma list of those") from None
    if not out:
        raise ValueError(f"--num-instructions {text!r}: no lengths")
    return tuple(sorted(set(out)))


def _choices(text: str, known: Sequence[str], what: str, all_word: str | None = None) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if all_word and items == [all_word]:
        return list(known)
    for s in items:
        if s not in known:
            raise ValueError(f"unknown {what} {s!r} (known: {', '.join(known)}" + (f", {all_word}" if all_word else "")
                             + ")")
    return items


def _fmt(x, spec: str, none: str = "—") -> str:
    return none if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def format_table(results: Sequence[EvalResult], gaps: Sequence[tuple[float | None, float | None] | None] | None = None
                 ) -> str:
    """One line per result. `gaps` (parallel to results, `hcrl table2`): (ours, paper) reward minus the
    Near-Optimal expert's, or None for a row without one, printed as two more columns."""
    head = (f"{'world':<9} {'agent':<14} {'split':<10} {'lists':>5} {'episodes':>8}  {'reward':>14} {'paper':>7}"
            f"  {'success':>7} {'paper':>6}  {'steps':>6}  {'instr. done':>12}  {'wall s':>6}")
    if gaps is not None:
        head += f"  {'gap':>6} {'paper':>6}"
    lines = [head, "-" * len(head)]
    for i, r in enumerate(results):
        p = r.paper
        lens = r.num_instructions
        contiguous = lens is not None and list(lens) == list(range(lens[0], lens[-1] + 1))
        lens_text = (str(get_split(r.split).max_instructions) if lens is None else
                     str(lens[0]) if len(lens) == 1 else f"{lens[0]}-{lens[-1]}" if contiguous else
                     ",".join(map(str, lens)))
        reward = f"{r.reward:.2f} ±{r.reward_sem:.2f}" if not math.isnan(r.reward_sem) else f"{r.reward:.2f}"
        n = r.mean_num_instructions
        done = f"{r.instructions_completed:.2f}/" + (f"{n:g}" if float(n).is_integer() else f"{n:.1f}")
        lines.append(
            f"{r.world:<9} {r.agent:<14} {r.split:<10} {lens_text:>5} {r.episodes:>8}  {reward:>14} "
            f"{_fmt(p and p.reward, '.2f'):>7}  {100 * r.success:>6.1f}% "
            f"{(_fmt(p and p.success_pct, '.1f') + ('%' if p else '')):>6}  {r.steps:>6.1f}  {done:>12}  "
            f"{r.wall_s:>6.1f}")
        if gaps is not None:
            ours, paper_gap = gaps[i] or (None, None)
            lines[-1] += f"  {_fmt(ours, '+.2f'):>6} {_fmt(paper_gap, '+.2f'):>6}"
    lines.append("paper: Table 2 of Oh et al. for that agent, world and split ('—': none printed; the paper gives "
                 "figures only for each split's full list length, 10 best of 20 runs for learned agents)")
    if gaps is not None:
        lines.append("gap: the agent's reward minus the Near-Optimal expert's in the same world and split (negative: "
                     "it trails the expert), ours and the paper's")
    return "\n".join(lines)


def _main_3d(args: argparse.Namespace) -> int:
    """`hcrl eval --world 3d`: the 3D block world's experts (the only agents it has yet) on its splits."""
    from hcrl_ros.world3d import experts as E3, tasks as T3
    try:
        agents = [a.replace("-", "_") for a in _choices(args.agent, tuple(a.replace("_", "-") for a in E3.AGENTS),
                                                       "3D agent")]
        splits = _choices(args.split, tuple(T3.SPLITS), "3D split", all_word="all")
        if args.checkpoint or args.num_instructions or args.by_length:
            raise ValueError("--checkpoint, --num-instructions and --by-length do not apply to the 3D world yet")
    except ValueError as e:
        print(f"hcrl eval: {e}", file=sys.stderr)
        return 2
    results = [E3.evaluate(a, split, args.episodes, args.seed, batch=min(args.batch_size, 250))
               for a in agents for split in splits]
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else {"results": results}))
        return 0
    print(f"{'agent':<14} {'split':<6} {'episodes':>8} {'reward':>8} {'success':>8} {'steps':>6}  (3D world, seed "
          f"{args.seed})")
    for r in results:
        print(f"{r['agent']:<14} {r['split']:<6} {r['episodes']:>8} {r['reward']:>8.2f} {100 * r['success']:>7.1f}% "
              f"{r['steps']:>6.1f}")
    return 0


def learned_agent_options(agent: str, args: argparse.Namespace) -> dict | None:
    """The builder's options of a learned agent from an evaluation command's flags (its --device, and
    hierarchical's --subtask-checkpoint); None for the experts."""
    if not agent_spec(agent).needs_checkpoint:
        return None
    options = {"device": args.device}
    if getattr(args, "subtask_checkpoint", None):
        options["subtask_checkpoint"] = args.subtask_checkpoint
    return options


def main(args: argparse.Namespace) -> int:
    if args.world == "3d":
        return _main_3d(args)
    try:
        agents = _choices(args.agent, agent_names(), "agent")
        splits = _choices(args.split, tuple(SPLITS), "split", all_word="all")
        worlds = _choices(args.world, paper_results.WORLDS, "world", all_word="both")
        lengths = parse_num_instructions(args.num_instructions)
        for a in agents:  # fail before running anything
            spec = agent_spec(a)
            if spec.needs_checkpoint and args.checkpoint is None:
                raise ValueError(f"agent {a!r} needs --checkpoint")
            if args.subtask_checkpoint is not None and a != "hierarchical":
                raise ValueError(f"--subtask-checkpoint applies to the hierarchical agent, not {a!r}")
    except ValueError as e:
        print(f"hcrl eval: {e}", file=sys.stderr)
        return 2
    results = []
    total = time.perf_counter()
    for world in worlds:
        for agent in agents:
            for split in splits:
                try:
                    r = evaluate(agent, split, args.episodes, args.seed, forgiving=world == "forgiving",
                                 num_instructions=lengths, max_batch=args.batch_size,
                                 checkpoint=args.checkpoint if agent_spec(agent).needs_checkpoint else None,
                                 progress=not args.no_progress, agent_options=learned_agent_options(agent, args))
                except ValueError as e:
                    print(f"hcrl eval: {e}", file=sys.stderr)
                    return 2
                results.append(r)
                if not args.json and len(worlds) * len(agents) * len(splits) > 1 and not args.no_progress:
                    print(f"  {world} {agent} {split}: reward {r.reward:.2f}, success {100 * r.success:.1f}% "
                          f"({r.wall_s:.1f} s)", file=sys.stderr, flush=True)
    wall = time.perf_counter() - total
    if args.json:
        if len(results) == 1:
            print(json.dumps(results[0].as_dict(breakdown=args.by_length or None)))
        else:
            print(json.dumps({"results": [r.as_dict(breakdown=args.by_length or None) for r in results],
                              "wall_s": round(wall, 3)}))
        return 0
    print(format_table(results))
    if args.reward_parts:
        print("\nreward parts, means per episode (they add up to the reward):")
        print(f"{'world':<9} {'agent':<18} {'split':<10} {'reward':>7} {'steps':>7} {'water':>6} {'enemies':>7} "
              f"{'lists':>6}  {'water steps':>11} {'enemies transformed':>19} {'blocked moves':>13}")
        for r in results:
            parts = r.reward_parts()
            print(f"{r.world:<9} {r.agent:<18} {r.split:<10} {r.reward:>7.2f} {parts['steps']:>7.2f} "
                  f"{parts['water']:>+6.2f} {parts['enemies']:>+7.2f} {parts['lists_done']:>+6.2f}  "
                  f"{parts['water_steps']:>11.2f} {parts['enemies_transformed']:>19.2f} "
                  f"{parts['blocked_steps']:>13.2f}")
    if args.by_length:
        for r in results:
            print(f"\n{r.world} {r.agent} {r.split}, by number of instructions:")
            print(f"  {'n':>3} {'episodes':>8} {'reward':>8} {'success':>8} {'steps':>7} {'done':>6}")
            for k, s in r.by_num_instructions().items():
                print(f"  {k:>3} {s['episodes']:>8} {s['reward']:>8.2f} {100 * s['success']:>7.1f}% "
                      f"{s['steps']:>7.1f} {s['instructions_completed']:>6.2f}")
    print(f"total wall-clock {wall:.1f} s")
    return 0
