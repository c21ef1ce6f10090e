"""Recorded episodes: the messages of each episode grouped by step, and rebuilt as arrays for training.

    for group in iter_episodes(bags):  # RecordedEpisode: one episode's messages by (episode, step)
        group.observations[step], group.actions[step], group.summary, group.complete, ...

    reader = EpisodeReader(["bags/run1", "bags/run2/run2_0.mcap"])
    for ep in reader:                  # Episode objects, one at a time, as the stream completes them
        ep.observations, ep.actions, ep.rewards, ep.subtasks, ...
    reader.report                      # EpisodeReport: kept / skipped (counts by reason), damage, duplicates

Streaming. Each bag (a rosbag2 directory or a bare .mcap file, also a truncated one) is read message by
message (`iter_episodes` over the tolerant BagReader; no rclpy: messages are decoded from the definitions
stored in the file), which groups the messages of each episode and hands a group out once the
recording has moved two episodes past it; only those groups are held in memory. Bags are read one after
another; episode numbers restart with every `hcrl run`, so an episode is keyed by (bag file, episode) and its
messages by their (episode, step) fields, never by arrival order (the recorder receives the six topics
independently: the next episode's instruction list may come before the last action of this one).

What one training Episode holds (T = steps taken; one lock-step round per step t = 0..T-1):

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
    world_3d             an episode of the 3D block world (Observation.world "3d"): 3D episodes are not
                         trainable offline yet (`hcrl bag info`, `hcrl render --bag` and `hcrl replay` read them)

The episode's instruction list is the one its observations name: the same run id, and the digest they carry
(docs/design.md §2). Anyone on the domain can publish on `instructions`, so a bag may hold other lists for an
episode (a spoofer's, another env's); they are dropped and counted (report.mismatched_lists). A recording made
before observations carried the binding has one list per episode, which is used.

A batched run's bag (the env's batch > 1: ObservationBatch, TerminationBatch, SubtaskArgumentsBatch, ActionBatch)
is split back into the same per-episode messages: each element is grouped as the single message it is, so
every reader here takes a batched bag as a single one.

Identical copies of a message (the env re-sends an observation that got no answer, and the controllers
their answers) are expected and dropped (report.duplicates). An episode whose EpisodeSummary is missing but
whose terminal observation is there is complete (the summary is only a cross-check) and counted in
report.without_summary.
"""
from __future__ import annotations

import heapq
import logging
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from hcrl_ros.batches import BATCH_LAYOUTS, BatchShapeError
from hcrl_ros.protocol import instructions_digest
from hcrl_ros.world.experts import events_from_observations
from hcrl_ros.world.objects import GRID_SIZE, NUM_ACTIONS, NUM_CHANNELS, NUM_OBJECTS, NUM_VERBS
from hcrl_ros.world.world import subtask_done

from .reader import BagReader

log = logging.getLogger("hcrl_ros.bags")

_GRID_BYTES = NUM_CHANNELS * GRID_SIZE * GRID_SIZE
# An episode still incomplete when observations of an episode this many numbers later arrive is given up
# (its missing messages will not come: the recorder receives each round within milliseconds).
WINDOW = 2
# Messages are grouped in publish-time order within this much log time: a reliable writer that matched the
# recorder's reader before the reader matched it resends its first samples once the reader catches up,
# with their publish times but later receive times (seen once: a run's first 20 answers read late).
REORDER_WINDOW_NS = 2_000_000_000

SKIP_REASONS = ("aborted", "not_recorded", "incomplete_at_end", "missing_observation", "missing_action", "missing_subtask",
                "missing_termination", "missing_instructions", "inconsistent", "conflicting_duplicate", "invalid",
                "world_3d")


# ------------------------------------------------------------------------------------ grouping by episode
# The message type of each part of an episode, and the attribute of RecordedEpisode it goes to.
_PART_OF_TYPE = {
    "hcrl_msgs/msg/InstructionList": "instructions",
    "hcrl_msgs/msg/Observation": "observations",
    "hcrl_msgs/msg/Termination": "terminations",
    "hcrl_msgs/msg/SubtaskArguments": "subtasks",
    "hcrl_msgs/msg/Action": "actions",
    "hcrl_msgs/msg/EpisodeSummary": "summary",
}
_ROUND_PARTS = ("observations", "terminations", "subtasks", "actions")
# The batched rounds' messages (docs/design.md §2): each element is the single protocol's message, and is
# grouped as one: the part it goes to and how the message's arrays split into elements.
_BATCH_OF_TYPE = {layout.type_name: (_PART_OF_TYPE[layout.element_type], layout) for layout in BATCH_LAYOUTS.values()}
OBSERVATION_TYPES = ("hcrl_msgs/msg/Observation", "hcrl_msgs/msg/ObservationBatch")  # what carries observations
BATCH_TYPES = tuple(_BATCH_OF_TYPE)


def _content(part: str, msg) -> tuple:
    """What two copies of a round message must agree on to be the same message re-sent (stamps may differ)."""
    if part == "observations":
        return (bytes(msg.grid), bool(msg.done), round(float(msg.reward), 6))
    if part == "actions":
        return (int(msg.action), round(float(msg.probability), 6))
    if part == "subtasks":
        return (int(msg.verb), int(msg.target))
    if part == "instructions":
        return (_run_id(msg), _list_digest(msg))
    return (int(msg.verb), int(msg.target), bool(msg.terminated))


def _run_id(msg) -> str:
    return str(getattr(msg, "run_id", ""))  # '' in bags recorded before messages carried it


def _list_digest(msg) -> str:
    return instructions_digest(msg.split, bytes(msg.kinds), bytes(msg.objects), msg.texts, msg.max_steps)


@dataclass
class RecordedEpisode:
    """One episode's decoded messages from one bag file, by step (episode numbers restart with every env run).
    Identical re-sent copies of a round message (the env re-sends an unanswered observation, the controllers
    their answers) are counted in `duplicates` and dropped; a different message at a step already held is a
    conflict, named in `conflicts` (the first copy is kept)."""
    source: str
    episode: int
    instruction_lists: list = field(default_factory=list)  # every different InstructionList of the episode
    observations: dict = field(default_factory=dict)  # step -> Observation
    terminations: dict = field(default_factory=dict)  # step -> Termination
    subtasks: dict = field(default_factory=dict)      # step -> SubtaskArguments
    actions: dict = field(default_factory=dict)       # step -> Action
    summary: Any = None  # EpisodeSummary, None if the recording ended first
    duplicates: int = 0
    conflicts: list = field(default_factory=list)
    done_step: int | None = None  # the first step whose observation is done

    def add(self, part: str, msg) -> None:
        if part == "summary":
            self.summary = msg
            return
        if part == "instructions":
            if any(_content(part, held) == _content(part, msg) for held in self.instruction_lists):
                self.duplicates += 1
            else:
                self.instruction_lists.append(msg)
            return
        table, step = getattr(self, part), int(msg.step)
        held = table.get(step)
        if held is not None:
            if _content(part, held) == _content(part, msg):
                self.duplicates += 1
            else:
                self.conflicts.append(f"two different {part} messages at step {step}")
            return
        table[step] = msg
        if part == "observations" and msg.done:  # a second done step makes _build's "inconsistent"
            self.done_step = step if self.done_step is None else min(self.done_step, step)

    @property
    def steps(self) -> list[int]:
        return sorted(self.observations)

    @property
    def bindings(self) -> set[tuple[str, str]]:
        """{(run_id, instructions_digest)} of the episode's observations: one pair in a sound recording,
        ('', '') in one made before observations carried them."""
        return {(_run_id(o), str(getattr(o, "instructions_digest", ""))) for o in self.observations.values()}

    def bound_instructions(self):
        """(the InstructionList the observations name or None, the number of other lists of the episode)."""
        bindings = self.bindings
        if len(bindings) != 1:
            return None, len(self.instruction_lists)
        (run_id, digest), = bindings
        if not digest:  # recorded before the binding: only an episode's single list can be told to be its own
            found = self.instruction_lists if len(self.instruction_lists) == 1 else []
        else:
            found = [m for m in self.instruction_lists if _content("instructions", m) == (run_id, digest)]
        return (found[0] if found else None), len(self.instruction_lists) - len(found)

    @property
    def message_count(self) -> int:
        """Every message of the episode read from the bag, copies included."""
        return (sum(len(getattr(self, part)) for part in _ROUND_PARTS) + (self.summary is not None)
                + len(self.instruction_lists) + self.duplicates + len(self.conflicts))

    @property
    def complete(self) -> bool:
        """Summary recorded, observations 0, 1, ..., n with no gap, only the last done, one termination,
        subtask and action for every observation before it, and no conflicting copies."""
        steps = self.steps
        if self.summary is None or not steps or steps != list(range(len(steps))) or self.conflicts:
            return False
        if self.done_step != steps[-1]:
            return False
        acted = steps[:-1]
        return all(sorted(getattr(self, part)) == acted for part in ("terminations", "subtasks", "actions"))


class EpisodeGrouping:
    """Iterate RecordedEpisode groups of one or many bags in log-time order, each once the recording has moved
    past it (its summary may be None if the recording was cut short). A recorder that joined late also gets
    up to 100 earlier summaries (transient_local): those come as episodes with a summary and no observations.

    After iterating: `late` counts messages that came after their episode was handed out (dropped), except
    summaries, which are kept in `late_summaries` ((file, EpisodeSummary) pairs): a recorder whose summary
    subscription matched late receives the env's earlier ones (transient_local) episodes later, with the
    log time of their arrival. `problems` lists the bags' damage (truncation, undecodable messages).
    topics: read only these."""

    def __init__(self, paths, *, on_damage: str = "warn", topics: Iterable[str] | None = None):
        # only the protocol's types are decoded: a bag's other topics (the env's view/image) are skipped
        self.reader = BagReader(paths, topics=topics, types={**_PART_OF_TYPE, **_BATCH_OF_TYPE}, decode=True,
                                on_damage=on_damage)
        self.late = 0
        self.late_summaries: list[tuple[str, object]] = []

    @property
    def problems(self) -> list[str]:
        return self.reader.problems

    def __iter__(self) -> Iterator[RecordedEpisode]:
        # Messages of different topics (and publishers) are received in slightly different orders than they
        # were sent: the summary before the last observation, the last action after the next episode's first
        # observation (seen with `hcrl run`). So an episode is handed out only once its file has observations
        # of the episode after next, or at the end; a message that comes later still is dropped and counted.
        # Only observations move on: anyone can publish an instruction list for any episode number.
        # A batched run's episodes overlap (B in flight, numbers far apart): one of them is handed out once
        # two observation batches of its file have come without it (it ended or was aborted).
        open_episodes: dict[tuple[str, int], RecordedEpisode] = {}
        handed_out: set[tuple[str, int]] = set()
        observed: dict[str, int] = {}  # file -> the latest episode number of its observations
        batches: dict[str, int] = {}   # file -> observation batches read
        last_batch: dict[tuple[str, int], int] = {}  # a batched episode -> the last batch that held it
        for m in in_publish_order(self.reader, REORDER_WINDOW_NS):
            if m.type in _BATCH_OF_TYPE and m.message is not None:
                part, layout = _BATCH_OF_TYPE[m.type]
                try:
                    elements = layout.split(m.message)
                except BatchShapeError as err:
                    self.reader._problem(f"{m.file}: {err}")  # undecodable as a batch: its episodes lack it
                    continue
                if part == "observations":
                    count = batches[m.file] = batches.get(m.file, 0) + 1
                    last_batch.update(((m.file, int(e.episode)), count) for e in elements)
                for e in elements:
                    self._add(open_episodes, handed_out, m.file, m.type, part, e)
                if part == "observations":
                    gone = [k for k, c in last_batch.items() if k[0] == m.file and c <= count - 2]
                    for k in sorted(gone, key=lambda k: k[1]):
                        del last_batch[k]
                        if k in open_episodes:
                            handed_out.add(k)
                            yield open_episodes.pop(k)
                continue
            part = _PART_OF_TYPE.get(m.type)
            if part is None or m.message is None:
                continue
            self._add(open_episodes, handed_out, m.file, m.type, part, m.message)
            number = int(m.message.episode)
            if part == "observations" and number > observed.get(m.file, -1):
                observed[m.file] = number
                done = [k for k in open_episodes if k[0] == m.file and k[1] < number - 1]
                for k in sorted(done, key=lambda k: k[1]):
                    handed_out.add(k)
                    yield open_episodes.pop(k)
        yield from sorted(open_episodes.values(), key=lambda e: (e.source, e.episode))

    def _add(self, open_episodes, handed_out, file: str, type_name: str, part: str, message):
        """Put a message into its episode's group (one handed out already: a late message is dropped and
        counted, a late summary kept)."""
        number = int(message.episode)
        key = (file, number)
        ep = open_episodes.get(key)
        if ep is None:
            if key in handed_out and part == "summary":
                self.late_summaries.append((file, message))
                return
            if key in handed_out:
                self.late += 1
                log.warning("%s: a %s of episode %d came after the episode was handed out; dropped",
                            file, type_name.rsplit("/", 1)[-1], number)
                return
            ep = open_episodes[key] = RecordedEpisode(file, number)
        ep.add(part, message)


def in_publish_order(messages: Iterable, window_ns: int) -> Iterator:
    """The messages (in log-time order) in publish-time order, ties in arrival order: each is held until a
    message logged window_ns after its publish time has come, so one received up to window_ns late takes its
    place again. A publish time outside [log time - window_ns, log time] is another clock (a header stamp in
    sim time, a bag writer's default) and keeps the message where it was logged."""
    held: list = []  # heap of (order key, arrival, message)
    for arrival, m in enumerate(messages):
        key = m.publish_time if m.log_time - window_ns <= m.publish_time <= m.log_time else m.log_time
        heapq.heappush(held, (key, arrival, m))
        while held and held[0][0] <= m.log_time - window_ns:
            yield heapq.heappop(held)[2]
    while held:
        yield heapq.heappop(held)[2]


def iter_episodes(paths, *, on_damage: str = "warn", topics: Iterable[str] | None = None
                  ) -> Iterator[RecordedEpisode]:
    """Shorthand for iter(EpisodeGrouping(paths, ...)) (Observation.grid is bytes: np.frombuffer(o.grid,
    np.uint8).reshape(o.channels, o.height, o.width))."""
    return iter(EpisodeGrouping(paths, on_damage=on_damage, topics=topics))


# ------------------------------------------------------------------------------------- training episodes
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
    update: np.ndarray               # bool [T]  (SubtaskArguments.update)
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
    mismatched_lists: int = 0        # instruction lists not named by their episode's observations (dropped)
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
                "mismatched_lists": self.mismatched_lists,
                "without_summary": self.without_summary, "late_messages": self.late,
                "damage": list(self.damage), "details": [list(d) for d in self.details[:50]]}

    def line(self) -> str:
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        return (f"{self.episodes} episodes ({self.steps} steps, success {self.successes}/{self.episodes}) from "
                f"{len(self.bags)} bag(s), {self.messages} messages; skipped: {skipped}"
                + (f"; {self.duplicates} duplicate messages dropped" if self.duplicates else "")
                + (f"; {self.mismatched_lists} instruction lists not the episode's dropped"
                   if self.mismatched_lists else "")
                + (f"; {len(self.damage)} damage warning(s)" if self.damage else ""))


class _Broken(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(detail)
        self.reason, self.detail = reason, detail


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
        """iter_episodes groups the messages per (file, episode) as the stream moves on; here each group is
        checked and built. The last WINDOW episode numbers of the bag are held back until its end, so that an
        episode the bag's end cut short is told apart from one with a gap."""
        source = str(path)
        grouping = EpisodeGrouping(path, on_damage=self.on_damage)
        held: list[RecordedEpisode] = []
        try:
            for group in grouping:
                newest = max([group.episode] + [g.episode for g in held])
                held.append(group)
                ready = [g for g in held if g.episode <= newest - WINDOW]
                held = [g for g in held if g.episode > newest - WINDOW]
                for g in ready:
                    yield from self._finish(source, g, at_end=False)
            for g in held:
                yield from self._finish(source, g, at_end=True)
        finally:
            self.report.late += grouping.late
            self.report.damage.extend(grouping.problems)

    def _finish(self, source: str, group: RecordedEpisode, at_end: bool) -> Iterator[Episode]:
        self.report.duplicates += group.duplicates
        self.report.messages += group.message_count
        if group.observations:  # without them (a latched list only) no list can be told to be the episode's
            self.report.mismatched_lists += group.bound_instructions()[1]
        try:
            if group.conflicts:
                raise _Broken("conflicting_duplicate", group.conflicts[0])
            episode = _build(source, group, at_end)
        except _Broken as b:
            self.report.skipped[b.reason] += 1
            self.report.details.append((source, group.episode, b.reason, b.detail))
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


def _terminal_step(ep: RecordedEpisode, at_end: bool) -> int:
    """The step of the episode's done observation; _Broken when the episode was aborted, has no round messages,
    is a 3D one, or has no done observation in the bag."""
    summary = ep.summary
    if summary is not None and summary.aborted:
        raise _Broken("aborted", f"aborted at step {int(summary.steps)}: {summary.abort_reason or 'no reason given'}")
    if not (ep.observations or ep.terminations or ep.subtasks or ep.actions):
        raise _Broken("not_recorded", "no round messages (latched summary / instruction list only)")
    if any(getattr(m, "world", "") == "3d" for m in ep.observations.values()):
        raise _Broken("world_3d", "3D episodes are not trainable offline yet")
    if ep.done_step is None:
        if at_end:
            seen = max(ep.observations) if ep.observations else -1
            raise _Broken("incomplete_at_end", f"the bag ends during the episode (last observation step {seen})")
        if summary is not None and int(summary.steps) not in ep.observations:
            raise _Broken("missing_observation", f"no observation at step {int(summary.steps)} (the terminal one)")
        raise _Broken("missing_observation", "no terminal observation (done) in the bag")
    return ep.done_step


def _check_every_step(ep: RecordedEpisode, T: int, at_end: bool) -> None:
    """An observation of each step 0..T, and a subtask, action and termination of each step before T."""
    for table, upto, name in ((ep.observations, T + 1, "observation"), (ep.subtasks, T, "subtask"),
                              (ep.actions, T, "action"), (ep.terminations, T, "termination")):
        missing = _missing(table, upto)
        if missing:
            reason = "incomplete_at_end" if at_end and table is ep.observations else f"missing_{name}"
            raise _Broken(reason, f"no {name} at step(s) {', '.join(map(str, missing[:5]))}"
                                  + (" ..." if len(missing) > 5 else ""))


def _instruction_list(ep: RecordedEpisode):
    """The InstructionList the episode's observations are bound to (one env run, one digest)."""
    if len(ep.bindings) > 1:
        raise _Broken("inconsistent", "observations of different env runs or instruction digests: "
                                      + ", ".join(f"run {r!r} digest {d!r}" for r, d in sorted(ep.bindings)))
    instr, others = ep.bound_instructions()
    if instr is None:
        (run_id, digest), = ep.bindings
        raise _Broken("missing_instructions", f"no InstructionList of run {run_id!r} with digest {digest!r}"
                                              + (f" ({others} other list(s) of the episode)" if others else ""))
    return instr


def _valid_arrays(ep: RecordedEpisode, obs_msgs: list, instr, T: int):
    """(grids, instruction kinds, instruction objects, subtasks, actions) as arrays, their shapes and ids
    checked; _Broken("invalid") otherwise."""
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
        kinds = np.frombuffer(bytes(instr.kinds), dtype=np.uint8).astype(np.int64)
        objects = np.frombuffer(bytes(instr.objects), dtype=np.uint8).astype(np.int64)
        if len(kinds) != len(objects) or not len(kinds):
            raise ValueError(f"instruction list with {len(kinds)} kinds and {len(objects)} objects")
        subtasks = np.array([(int(ep.subtasks[s].verb), int(ep.subtasks[s].target)) for s in range(T)],
                            dtype=np.int64).reshape(T, 2)
        actions = np.array([int(ep.actions[s].action) for s in range(T)], dtype=np.int64)
        if T and ((subtasks[:, 0] >= NUM_VERBS).any() or (subtasks[:, 1] >= NUM_OBJECTS).any()):
            raise ValueError("a subtask id out of range")
        if T and (actions >= NUM_ACTIONS).any():
            raise ValueError("an action id out of range")
    except ValueError as exc:
        raise _Broken("invalid", str(exc)) from None
    return grids, kinds, objects, subtasks, actions


def _consistent_outcome(obs_msgs: list, summary, T: int) -> tuple[np.ndarray, float, bool]:
    """(rewards, return, success) of the observations, which the rewards' sum, the done flags and the summary
    must agree with; _Broken("inconsistent") otherwise."""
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
    return rewards, episode_return, success


def _action_distributions(ep: RecordedEpisode, T: int) -> np.ndarray | None:
    """The recorded action distributions (NaN rows where a step has none), or None when no step has one."""
    probs = [list(ep.actions[s].probabilities) for s in range(T)]
    dists = None
    if any(len(p) for p in probs):
        dists = np.full((T, NUM_ACTIONS), np.nan, dtype=np.float32)
        for s, p in enumerate(probs):
            if len(p) == NUM_ACTIONS:
                dists[s] = p
    return dists


def _build(source: str, ep: RecordedEpisode, at_end: bool) -> Episode:
    number, summary = ep.episode, ep.summary
    T = _terminal_step(ep, at_end)
    _check_every_step(ep, T, at_end)
    instr = _instruction_list(ep)
    beyond = [s for table in (ep.observations, ep.terminations, ep.subtasks, ep.actions) for s in table
              if s > T or (table is not ep.observations and s == T)]
    if beyond:
        raise _Broken("inconsistent", f"messages after the terminal step {T} (step {min(beyond)})")

    obs_msgs = [ep.observations[s] for s in range(T + 1)]
    grids, kinds, objects, subtasks, actions = _valid_arrays(ep, obs_msgs, instr, T)
    rewards, episode_return, success = _consistent_outcome(obs_msgs, summary, T)
    term_sub = np.array([(int(ep.terminations[s].verb), int(ep.terminations[s].target)) if ep.terminations[s].in_force else (-1, -1)
                         for s in range(T)], dtype=np.int64).reshape(T, 2)
    return Episode(
        source=source, episode=number, split=str(instr.split),
        seed=int(summary.seed) if summary is not None else None,
        instruction_kinds=kinds, instruction_objects=objects, instruction_texts=tuple(instr.texts),
        max_steps=int(instr.max_steps),
        observations=grids.reshape(T + 1, NUM_CHANNELS, GRID_SIZE, GRID_SIZE),
        current_instruction=np.array([int(m.current_instruction) for m in obs_msgs], dtype=np.int64),
        rewards=rewards, episode_return=episode_return, success=success, subtasks=subtasks,
        pointer=np.array([int(ep.subtasks[s].pointer) for s in range(T)], dtype=np.int64),
        update=np.array([bool(ep.subtasks[s].update) for s in range(T)], dtype=bool),
        update_probability=np.array([float(ep.subtasks[s].update_probability) for s in range(T)], dtype=np.float32),
        actions=actions,
        action_probability=np.array([float(ep.actions[s].probability) for s in range(T)], dtype=np.float32),
        action_probabilities=_action_distributions(ep, T), termination_subtask=term_sub,
        termination_probability=np.array([float(ep.terminations[s].probability) for s in range(T)], dtype=np.float32),
        terminated=np.array([bool(ep.terminations[s].terminated) for s in range(T)], dtype=bool),
        has_summary=summary is not None,
    )


__all__ = ["Episode", "EpisodeGrouping", "EpisodeReader", "EpisodeReport", "RecordedEpisode", "SKIP_REASONS",
           "iter_episodes", "read_episodes"]
