"""The env's rounds: the episodes that the rows of one batched world run, one row for the single protocol, B
for a batched env (docs/design.md §2, "Batched rounds"). Each episode keeps what the protocol gives it: its own
number (counted from `first_episode` as episodes start), steps, instruction list (announced as it starts) and
digest, and its answer for the current step (the action, matched to the episode by its key).

The core builds what the node publishes, as protocol values: the observations' ObservationInfo, a terminal
observation's, an ended episode's Summary; the node turns them into messages, keeps the deadlines and says
when to step. `announce(instructions, episode)` publishes an episode's list and returns its digest.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from hcrl_ros.protocol import ObservationInfo
from hcrl_ros.rounds.keys import Ignored, Key, classify_answer
from hcrl_ros.rounds.spec import Rejected


@dataclass
class Row:
    """The episode a row of the world runs (episode -1: idle, no episode to run)."""
    episode: int = -1
    step: int = 0
    instructions: list = field(default_factory=list)
    digest: str = ""
    map_size: int = 0
    action: int | None = None  # the action of the current step, once it came
    last_key: Key | None = None  # the key of the action applied before (a second copy of it is a duplicate)

    @property
    def key(self) -> Key:
        return self.episode, self.step


@dataclass(frozen=True)
class Summary:
    """An ended episode, as its EpisodeSummary says it."""
    episode: int
    steps: int
    episode_return: float
    success: bool
    instructions_completed: int
    num_instructions: int
    aborted: bool = False
    abort_reason: str = ""


class EnvRounds:
    """The rows of `world` (the node may give it another world between episodes: a goal's, a new list's);
    `adapter` (hcrl_ros/ros/worlds.py) says what a row's state and map size are."""

    def __init__(self, world, adapter, *, run_id: str, first_episode: int, max_episodes: int,
                 announce: Callable[[list, int], str], ignored: Ignored):
        self.world, self.adapter, self.run_id = world, adapter, run_id
        self.max_episodes, self.announce, self.ignored = max_episodes, announce, ignored
        self.rows = [Row() for _ in range(world.num_envs)]
        self.by_episode: dict[int, int] = {}  # episode -> row
        self.next_episode = first_episode
        self.ended_keys: dict[int, Key] = {}  # the last applied key of recently ended episodes (copies of it)
        self.started = self.finished = self.aborted = 0
        self.steps = 0  # environment steps applied (rows stepped)

    # ------------------------------------------------------------------ episodes
    def may_start(self) -> bool:
        """Whether another episode may start (`episodes` counts the episodes started)."""
        return not self.max_episodes or self.started < self.max_episodes

    def start_row(self, i: int) -> None:
        """Row i's world episode (just reset) becomes the env's next episode; its list is announced."""
        row, w = self.rows[i], self.world
        row.episode, row.step, row.action = self.next_episode, 0, None
        self.next_episode += 1
        self.started += 1
        self.by_episode[row.episode] = i
        row.instructions = w.instruction_list(i)
        row.map_size = self.adapter.map_size(w, i)
        row.digest = self.announce(row.instructions, row.episode)

    def live(self) -> list[int]:
        return [i for i, row in enumerate(self.rows) if row.episode >= 0]

    def info(self, i: int, reward: float = 0.0) -> ObservationInfo:
        """The ObservationInfo of row i's current observation (`reward`: of the step that led to it)."""
        w, row = self.world, self.rows[i]
        current, num = int(w.current_instruction[i]), int(w.num_instructions[i])
        return ObservationInfo(
            episode=row.episode, step=row.step, map_size=row.map_size, agent_row=int(w.agent[i, 0]),
            agent_col=int(w.agent[i, 1]), reward=reward, episode_return=float(w.episode_return[i]), done=False,
            success=False, instructions_completed=current, num_instructions=num, current_instruction=current,
            current_instruction_text=row.instructions[current].text if current < num else "",
            run_id=self.run_id, instructions_digest=row.digest)

    def terminal(self, i: int, reward: np.ndarray, info) -> tuple[Any, ObservationInfo]:
        """(state, ObservationInfo) of the terminal observation of row i's episode, which ended in the step just
        taken (`reward`, `info`: that step's; the world has reset the row already)."""
        row = self.rows[i]
        state, (agent_row, agent_col) = self.adapter.terminal_state(self.world, info, i)
        completed, num = int(info.instructions_completed[i]), int(info.num_instructions[i])
        return state, ObservationInfo(
            episode=row.episode, step=int(info.steps[i]), map_size=row.map_size, agent_row=agent_row,
            agent_col=agent_col, reward=float(reward[i]), episode_return=float(info.episode_return[i]), done=True,
            success=bool(info.success[i]), instructions_completed=completed, num_instructions=num,
            current_instruction=completed,
            current_instruction_text=row.instructions[completed].text if completed < num else "",
            run_id=self.run_id, instructions_digest=row.digest)

    def end_row(self, i: int, terminal: ObservationInfo | None = None, reason: str = "") -> Summary:
        """Row i's episode ends, at its terminal observation or (`reason`) aborted; the row goes idle."""
        row, w = self.rows[i], self.world
        if terminal is not None:
            summary = Summary(row.episode, terminal.step, terminal.episode_return, terminal.success,
                              terminal.instructions_completed, terminal.num_instructions)
        else:
            summary = Summary(row.episode, row.step, float(w.episode_return[i]), False, int(w.current_instruction[i]),
                              int(w.num_instructions[i]), aborted=True, abort_reason=reason)
        self.finished += 1
        self.aborted += summary.aborted
        del self.by_episode[row.episode]
        if row.last_key is not None and row.last_key[0] == row.episode:
            self.ended_keys[row.episode] = row.last_key
            if len(self.ended_keys) > 4 * len(self.rows):
                del self.ended_keys[min(self.ended_keys)]
        row.episode = -1
        return summary

    # ------------------------------------------------------------------ rounds
    def take_actions(self, actions: list, topic: str, convert: Callable) -> None:
        """Action messages (or an ActionBatch's elements), each kept for its episode's current step when it
        answers it (`convert(msg)`: its action id, or raises Rejected); the others are counted."""
        for a in actions:
            key = (a.episode, a.step)
            i = self.by_episode.get(a.episode)
            row = self.rows[i] if i is not None else None
            current = row.key if row is not None else None
            kind = classify_answer(key, current, row is not None and row.action is not None,
                                   row.last_key if row is not None else self.ended_keys.get(a.episode))
            if row is None and kind == "out_of_order" and a.episode < self.next_episode:
                kind = "stale"  # an episode that has ended
            if kind != "ok":
                self.ignored(topic, kind, f"episode {key[0]} step {key[1]} (current: {current})")
                continue
            try:
                row.action = convert(a)
            except Rejected as err:
                self.ignored(topic, "invalid", f"episode {key[0]} step {key[1]}: {err}")

    def answered(self) -> bool:
        """Whether every episode in flight has its action."""
        return not self.unanswered()

    def any_answered(self) -> bool:
        return any(row.action is not None for row in self.rows)

    def step(self):
        """Step the world with the actions that came (idle rows: no-ops). Returns (rows stepped, reward, done,
        info) as the world's step does."""
        live = self.live()
        actions = np.array([row.action or 0 for row in self.rows], dtype=np.int64)
        _, reward, done, info = self.world.step(actions)
        self.steps += len(live)
        for i in live:
            row = self.rows[i]
            row.last_key, row.action, row.step = row.key, None, row.step + 1
        return live, reward, done, info

    def unanswered(self) -> list[int]:
        return [i for i in self.live() if self.rows[i].action is None]
