"""Recorded bags -> episodes: the offline trainer's input, rebuilt exactly from the messages.

    reader = EpisodeReader(["bags/run1", "bags/run2/run2_0.mcap"])
    for ep in reader:                  # Episode objects, one at a time, as the stream completes them
        ep.observations, ep.actions, ep.rewards, ep.subtasks, ...
    reader.report                      # EpisodeReport: kept / skipped (counts by reason), damage, duplicates

Streaming. Each bag (a rosbag2 directory or a bare .mcap file, also a truncated one) is read message by
message (`hcrl_ros.ros.bag.iter_episodes` over its tolerant BagReader; no rclpy: messages are decoded from
the definitions stored in the file), which groups the messages of each episode and hands a group out once the
recording has moved two episodes past it; only those groups are held in memory. Bags are read one after
another; episode numbers restart with every `hcrl run`, so an episode is keyed by (bag file, episode) and its
messages by their (episode, step) fields, never by arrival order (the recorder receives the six topics
independently: the next episode's instruction list may come before the last action of this one).

What one episode holds (T = steps taken; one lock-step round per step t = 0..T-1):

    observations  uint8 [T+1, 18, 10, 10]  s_0 .. s_T (Observation.grid; s_T is the terminal observation)
    rewards       float32 [T]              reward of step t (Observation(t+1).reward)
    subtasks      int64 [T, 2]             g_t = (verb, target) of SubtaskArguments(t)
    actions       int64 [T]                a_t (Action(t).action)
    action_probability  float32 [T]        the behaviour policy's probability of a_t (Action.probability)
    action_probabilities float32 [T, 13] | None   the recorded distributions (NaN rows where a step has none;
                                           None when no step has one, e.g. the deterministic experts)
    termination_*  [T]                     Termination(t): beta(s_t, g_{t-1}) as the recorded controller
                                           predicted it (subtask -1 at t = 0: none in force). No Termination
                                           is sent for the terminal observation, so s_T has none.
    done / success / timeout               from the terminal Observation (and EpisodeSummary, cross-checked)

Broken episodes are skipped and counted by reason (EpisodeReport.skipped), the rest is used:

    aborted              the EpisodeSummary says aborted (a node timed out, a shutdown)
    not_recorded         only an EpisodeSummary (and/or InstructionList): latched messages of an episode that
                         ended before the recorder joined
    incomplete_at_end    the bag ended during the episode (truncated or killed recorder, or the recording
                         stopped) - the bag's damage warnings are in report.damage
    missing_observation, missing_action, missing_subtask, missing_termination, missing_instructions
                         a gap: a message of a step (or the episode's InstructionList) is not in the bag,
                         though later episodes are (a dropped message, or a recorder started mid-episode)
    inconsistent         the messages contradict each other (summary steps / return / success, rewards that
                         don't add up, a done flag before the last step, steps beyond the end)
    conflicting_duplicate  two different messages with the same (episode, step) on one topic
    invalid              a message that does not decode into a valid grid / ids

Identical copies of a message (the env re-sends an observation that got no answer, and the controllers
their answers) are expected and dropped (report.duplicates). An episode whose EpisodeSummary is missing but
whose terminal observation is there is complete (the summary is only a cross-check) and counted in
report.without_summary.
"""
from __future__ import annotations

import logging
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from hcrl_ros.world.experts import events_from_observations
from hcrl_ros.world.objects import GRID_SIZE, NUM_ACTIONS, NUM_CHANNELS, NUM_OBJECTS, NUM_VERBS
from hcrl_ros.world.world import subtask_done

_GRID_BYTES = NUM_CHANNELS * GRID_SIZE * GRID_SIZE
# An episode still incomplete when observations of an episode this many numbers later arrive is given up
# (its missing messages will not come: the recorder receives each round within milliseconds).
WINDOW = 2

SKIP_REASONS = ("aborted", "not_recorded", "incomplete_at_end", "missing_observation", "missing_action", "missing_subtask",
                "missing_termination", "missing_instructions", "inconsistent", "conflicting_duplicate", "invalid")


@dataclass
class Episode:
    """One recorded episode, rebuilt from its messages (see the module docstring for the fields)."""
    source: str                      # the bag (directory or .mcap file) it was read from
    episode: int
    split: str
    seed: int | None                 # EpisodeSummary.seed (None without a summary)
    instruction_kinds: np.ndarray    # int64 [n]
    instruction_objects: np.ndarray  # int64 [n]
    instruction_texts: tuple
    max_steps: int
    observations: np.ndarray         # uint8 [T+1, 18, 10, 10]
    current_instruction: np.ndarray  # int64 [T+1] (Observation.current_instruction)
    rewards: np.ndarray              # float32 [T]
    episode_return: float
    success: bool
    subtasks: np.ndarray             # int64 [T, 2]
    pointer: np.ndarray              # int64 [T]  (SubtaskArguments.pointer)
    updated: np.ndarray              # bool [T]
    update_probability: np.ndarray   # float32 [T]
    actions: np.ndarray              # int64 [T]
    action_probability: np.ndarray   # float32 [T]
    action_probabilities: np.ndarray | None  # float32 [T, 13] (NaN rows: none recorded) or None
    termination_subtask: np.ndarray  # int64 [T, 2], (-1, -1) where no subtask was in force (t = 0)
    termination_probability: np.ndarray  # float32 [T]
    terminated: np.ndarray           # bool [T]
    has_summary: bool = True

    @property
    def steps(self) -> int:
        return len(self.actions)

    @property
    def done(self) -> bool:
        return True  # only complete episodes are built

    @property
    def timeout(self) -> bool:
        return not self.success

    def events(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(visited, picked, transformed) [T] of each step t (s_t --a_t--> s_{t+1}), by the world's rules."""
        return events_from_observations(self.observations[:-1], self.observations[1:], self.actions)

    def accomplished(self, subtasks: np.ndarray | None = None) -> np.ndarray:
        """bool [T]: did step t (s_t --a_t--> s_{t+1}) accomplish subtasks[t] (default g_t)? Recomputed by
        the world's termination oracle (`events_from_observations` + `subtask_done`), independent of what
        the recorded controller predicted."""
        g = self.subtasks if subtasks is None else np.asarray(subtasks)
        visited, picked, transformed = self.events()
        return subtask_done(g[:, 0], g[:, 1], visited, picked, transformed)

    def termination_labels(self) -> np.ndarray:
        """bool [T]: the recomputed label of beta(s_{t+1}, g_t) for t = 0..T-1, i.e. of the Termination that
        follows step t (the last one, for the terminal observation, is never sent but is labelled here)."""
        return self.accomplished(self.subtasks)

    def recorded_termination_labels(self) -> np.ndarray:
        """bool [T]: the same labels as the recorded controller decided them (Termination(t+1).terminated);
        the terminal observation has no Termination message, so its label is the recomputed one."""
        labels = self.termination_labels().copy()
        labels[:-1] = self.terminated[1:]
        return labels


@dataclass
class EpisodeReport:
    """What an EpisodeReader saw. `skipped` counts broken episodes by reason; `details` names them."""
    bags: list = field(default_factory=list)
    messages: int = 0
    episodes: int = 0                # kept (complete) episodes
    steps: int = 0                   # steps of the kept episodes
    successes: int = 0
    skipped: Counter = field(default_factory=Counter)
    details: list = field(default_factory=list)  # (source, episode, reason, detail)
    duplicates: int = 0              # identical copies dropped
    without_summary: int = 0         # kept episodes that had no EpisodeSummary
    damage: list = field(default_factory=list)   # the bags' damage warnings (truncation, ...)
    late: int = 0                    # messages that came after their episode was handed out (dropped)

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())

    def as_dict(self) -> dict:
        return {"bags": list(self.bags), "messages": self.messages, "episodes": self.episodes,
                "steps": self.steps, "successes": self.successes, "skipped": dict(self.skipped),
                "skipped_total": self.skipped_total, "duplicates": self.duplicates,
                "without_summary": self.without_summary, "late_messages": self.late,
                "damage": list(self.damage), "details": [list(d) for d in self.details[:50]]}

    def line(self) -> str:
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        return (f"{self.episodes} episodes ({self.steps} steps, success {self.successes}/{self.episodes}) from "
                f"{len(self.bags)} bag(s), {self.messages} messages; skipped: {skipped}"
                + (f"; {self.duplicates} duplicate messages dropped" if self.duplicates else "")
                + (f"; {len(self.damage)} damage warning(s)" if self.damage else ""))


class _Broken(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


class _Open:
    """The messages of one episode by step (from bag.iter_episodes' grouping), checked for conflicts."""
    __slots__ = ("instructions", "obs", "term", "sub", "act", "summary", "done_step", "broken")

    def __init__(self):
        self.instructions = None
        self.obs: dict = {}
        self.term: dict = {}
        self.sub: dict = {}
        self.act: dict = {}
        self.summary = None
        self.done_step: int | None = None
        self.broken: _Broken | None = None


def _content(role: str, msg):
    """What two copies of a message must agree on (header stamps may differ)."""
    if role == "obs":
        return (bytes(msg.grid), bool(msg.done), round(float(msg.reward), 6))
    if role == "act":
        return (int(msg.action), round(float(msg.probability), 6))
    if role == "sub":
        return (int(msg.verb), int(msg.target))
    return (int(msg.verb), int(msg.target), bool(msg.terminated))


class _BagWarnings(logging.Handler):
    """Collects what hcrl_ros.bag logs at warning level while a bag is read (damage, late messages)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


class EpisodeReader:
    """Stream Episode objects out of one or many bags (directories or .mcap files); see the module docstring.

    on_damage: what the bag reader does on a truncated/damaged file ('warn' (default), 'ignore' or 'raise');
    either way the damage is listed in report.damage and the episodes it cut short are skipped as
    incomplete_at_end. max_episodes: stop after handing out this many.
    """

    def __init__(self, paths, *, on_damage: str = "warn", max_episodes: int | None = None):
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.paths = [Path(p) for p in paths]
        self.on_damage = on_damage
        self.max_episodes = max_episodes
        self.report = EpisodeReport(bags=[str(p) for p in self.paths])

    def __iter__(self) -> Iterator[Episode]:
        for path in self.paths:
            for ep in self._read_bag(path):
                yield ep
                if self.max_episodes is not None and self.report.episodes >= self.max_episodes:
                    return

    def _read_bag(self, path: Path) -> Iterator[Episode]:
        """bag.iter_episodes groups the messages per (file, episode) as the stream moves on; here each group is
        checked and built. The last WINDOW episode numbers of the bag are held back until its end, so that an
        episode the bag's end cut short is told apart from one with a gap."""
        from hcrl_ros.ros.bag import iter_episodes

        source = str(path)
        capture = _BagWarnings()
        logger = logging.getLogger("hcrl_ros.bag")
        logger.addHandler(capture)
        held: list = []
        try:
            for raw in iter_episodes(path, on_damage=self.on_damage):
                newest = max([raw.episode] + [r.episode for r in held])
                held.append(raw)
                ready = [r for r in held if r.episode <= newest - WINDOW]
                held = [r for r in held if r.episode > newest - WINDOW]
                for r in ready:
                    yield from self._finish(source, r, at_end=False)
            for r in held:
                yield from self._finish(source, r, at_end=True)
        finally:
            logger.removeHandler(capture)
            for text in capture.messages:  # late messages are bag.iter_episodes' business, not damage
                if "after the episode was handed out" in text:
                    self.report.late += 1
                else:
                    self.report.damage.append(text)

    def _group(self, raw) -> _Open:
        ep = _Open()
        ep.instructions, ep.summary = raw.instructions, raw.summary
        self.report.duplicates += int(raw.duplicates)
        self.report.messages += (len(raw.observations) + len(raw.terminations) + len(raw.subtasks)
                                 + len(raw.actions) + (raw.summary is not None) + (raw.instructions is not None)
                                 + int(raw.duplicates))
        for role, items in (("obs", raw.observations), ("term", raw.terminations), ("sub", raw.subtasks),
                            ("act", raw.actions)):
            table = getattr(ep, role)
            for msg in items:
                step = int(msg.step)
                if step in table:
                    if _content(role, table[step]) == _content(role, msg):
                        self.report.duplicates += 1
                    elif ep.broken is None:
                        ep.broken = _Broken("conflicting_duplicate", f"two different {role} messages at step {step}")
                    continue
                table[step] = msg
                if role == "obs" and msg.done:
                    if ep.done_step is not None and ep.broken is None:
                        ep.broken = _Broken("inconsistent", f"done at steps {ep.done_step} and {step}")
                    ep.done_step = step if ep.done_step is None else min(ep.done_step, step)
        return ep

    def _finish(self, source: str, raw, at_end: bool) -> Iterator[Episode]:
        number = int(raw.episode)
        ep = self._group(raw)
        try:
            if ep.broken is not None:
                raise ep.broken
            episode = _build(source, number, ep, at_end)
        except _Broken as b:
            self.report.skipped[b.reason] += 1
            self.report.details.append((source, number, b.reason, b.detail))
            return
        self.report.episodes += 1
        self.report.steps += episode.steps
        self.report.successes += int(episode.success)
        self.report.without_summary += not episode.has_summary
        yield episode


def read_episodes(paths, **kwargs) -> tuple[list[Episode], EpisodeReport]:
    """Every complete episode of the bags as a list (for small bags and tests), with the report."""
    reader = EpisodeReader(paths, **kwargs)
    episodes = list(reader)
    return episodes, reader.report


# ------------------------------------------------------------------------------------------ building one
def _missing(table: dict, upto: int) -> list[int]:
    return [s for s in range(upto) if s not in table]


def _build(source: str, number: int, ep: _Open, at_end: bool) -> Episode:
    summary = ep.summary
    if summary is not None and summary.aborted:
        raise _Broken("aborted", f"aborted at step {int(summary.steps)}: {summary.abort_reason or 'no reason given'}")
    if not (ep.obs or ep.term or ep.sub or ep.act):
        raise _Broken("not_recorded", "no round messages (latched summary / instruction list only)")
    T = ep.done_step
    if T is None:
        if at_end:
            seen = max(ep.obs) if ep.obs else -1
            raise _Broken("incomplete_at_end", f"the bag ends during the episode (last observation step {seen})")
        if summary is not None and int(summary.steps) not in ep.obs:
            raise _Broken("missing_observation", f"no observation at step {int(summary.steps)} (the terminal one)")
        raise _Broken("missing_observation", "no terminal observation (done) in the bag")

    def gap(role: str, table: dict, upto: int, name: str):
        missing = _missing(table, upto)
        if missing:
            reason = "incomplete_at_end" if at_end and role == "obs" else f"missing_{name}"
            raise _Broken(reason, f"no {name} at step(s) {', '.join(map(str, missing[:5]))}"
                                  + (" ..." if len(missing) > 5 else ""))

    gap("obs", ep.obs, T + 1, "observation")
    gap("sub", ep.sub, T, "subtask")
    gap("act", ep.act, T, "action")
    gap("term", ep.term, T, "termination")
    if ep.instructions is None:
        raise _Broken("missing_instructions", "no InstructionList for the episode")
    beyond = [s for table in (ep.obs, ep.term, ep.sub, ep.act) for s in table
              if s > T or (table is not ep.obs and s == T)]
    if beyond:
        raise _Broken("inconsistent", f"messages after the terminal step {T} (step {min(beyond)})")

    obs_msgs = [ep.obs[s] for s in range(T + 1)]
    try:
        grids = np.empty((T + 1, _GRID_BYTES), dtype=np.uint8)
        for s, m in enumerate(obs_msgs):
            if (m.channels, m.height, m.width) != (NUM_CHANNELS, GRID_SIZE, GRID_SIZE) or len(m.grid) != _GRID_BYTES:
                raise ValueError(f"observation {s}: shape {m.channels}x{m.height}x{m.width}, {len(m.grid)} bytes")
            grids[s] = np.frombuffer(bytes(m.grid), dtype=np.uint8)
        if grids.max(initial=0) > 1:
            raise ValueError("observation values are not binary")
        if not (grids[:, :GRID_SIZE * GRID_SIZE].sum(1) == 1).all():
            raise ValueError("an observation without exactly one agent cell")
        instr = ep.instructions
        kinds = np.frombuffer(bytes(instr.kinds), dtype=np.uint8).astype(np.int64)
        objects = np.frombuffer(bytes(instr.objects), dtype=np.uint8).astype(np.int64)
        if len(kinds) != len(objects) or not len(kinds):
            raise ValueError(f"instruction list with {len(kinds)} kinds and {len(objects)} objects")
        subtasks = np.array([(int(ep.sub[s].verb), int(ep.sub[s].target)) for s in range(T)],
                            dtype=np.int64).reshape(T, 2)
        actions = np.array([int(ep.act[s].action) for s in range(T)], dtype=np.int64)
        if T and ((subtasks[:, 0] >= NUM_VERBS).any() or (subtasks[:, 1] >= NUM_OBJECTS).any()):
            raise ValueError("a subtask id out of range")
        if T and (actions >= NUM_ACTIONS).any():
            raise ValueError("an action id out of range")
    except ValueError as exc:
        raise _Broken("invalid", str(exc)) from None

    rewards = np.array([float(obs_msgs[s + 1].reward) for s in range(T)], dtype=np.float32)
    final = obs_msgs[T]
    episode_return = float(final.episode_return)
    success = bool(final.success)
    if T and abs(float(np.sum(rewards, dtype=np.float64)) - episode_return) > 1e-3 * max(1.0, T):
        raise _Broken("inconsistent", f"rewards add up to {float(rewards.sum()):.3f}, return says {episode_return:.3f}")
    if any(m.done for m in obs_msgs[:-1]):
        raise _Broken("inconsistent", "done before the last observation")
    if summary is not None:
        if (int(summary.steps) != T or bool(summary.success) != success
                or not math.isclose(float(summary.episode_return), episode_return, abs_tol=1e-3)):
            raise _Broken("inconsistent", f"summary (steps {int(summary.steps)}, success {bool(summary.success)}, "
                                          f"return {float(summary.episode_return):.3f}) disagrees with the "
                                          f"observations (steps {T}, success {success}, return {episode_return:.3f})")
    probs = [list(ep.act[s].probabilities) for s in range(T)]
    dists = None
    if any(len(p) for p in probs):
        dists = np.full((T, NUM_ACTIONS), np.nan, dtype=np.float32)
        for s, p in enumerate(probs):
            if len(p) == NUM_ACTIONS:
                dists[s] = p
    term_sub = np.array([(-1, -1) if ep.term[s].verb_name == "none" else (int(ep.term[s].verb), int(ep.term[s].target))
                         for s in range(T)], dtype=np.int64).reshape(T, 2)
    return Episode(
        source=source, episode=number, split=str(instr.split),
        seed=int(summary.seed) if summary is not None else None,
        instruction_kinds=kinds, instruction_objects=objects, instruction_texts=tuple(instr.texts),
        max_steps=int(instr.max_steps),
        observations=grids.reshape(T + 1, NUM_CHANNELS, GRID_SIZE, GRID_SIZE),
        current_instruction=np.array([int(m.current_instruction) for m in obs_msgs], dtype=np.int64),
        rewards=rewards, episode_return=episode_return, success=success, subtasks=subtasks,
        pointer=np.array([int(ep.sub[s].pointer) for s in range(T)], dtype=np.int64),
        updated=np.array([bool(ep.sub[s].updated) for s in range(T)], dtype=bool),
        update_probability=np.array([float(ep.sub[s].update_probability) for s in range(T)], dtype=np.float32),
        actions=actions,
        action_probability=np.array([float(ep.act[s].probability) for s in range(T)], dtype=np.float32),
        action_probabilities=dists, termination_subtask=term_sub,
        termination_probability=np.array([float(ep.term[s].probability) for s in range(T)], dtype=np.float32),
        terminated=np.array([bool(ep.term[s].terminated) for s in range(T)], dtype=bool),
        has_summary=summary is not None,
    )


__all__ = ["Episode", "EpisodeReader", "EpisodeReport", "SKIP_REASONS", "read_episodes"]
