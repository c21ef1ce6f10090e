"""The subtask controller's rounds: on every observation s_t the termination b_t of the subtask in force
g_{t-1}, and on every subtask g_t an action a_t, for one episode or a batched env's many (the single protocol is
a batch of one).

A subtask may come before its observation (topics are not ordered; a meta controller that decides early does
not wait for the termination): it is kept for that round. While the meta controller decides, the action for
the subtask in force is computed ahead (a deterministic policy; a sampling one prepares its forward pass) and
used if the meta controller keeps that subtask, as it does in most rounds.

A controller that joins an episode after its step 0 (it restarted) does not know the subtask in force, nor
whether its predecessor answered that round: it stays silent on that round (neither termination nor action,
so it never contradicts what its predecessor said), takes the round's subtask as the one in force, and answers
from the next round.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

from hcrl_ros.rounds.episodes import EarlyAnswers, Episode, Followed, Seen
from hcrl_ros.rounds.keys import Ignored, Key, LatencyStats, classify_answer
from hcrl_ros.rounds.spec import SPEC_2D, world_spec

KEEP_EARLY = 4  # subtasks kept per episode in flight that came before their observation


@dataclass
class SubtaskEpisode(Episode):
    observation: Any = None                 # s_t as the policy reads it
    previous: Any = None                    # s_{t-1} (an episode's first step: s_t again)
    previous_action: int = -1               # a_{t-1} (-1: none)
    subtask: tuple[int, int] | None = None  # the subtask in force: the last one answered
    action: int | None = None               # a_t, once answered
    silent: bool = False                    # joined late: this round is its predecessor's
    ahead: tuple | None = None              # (subtask, action answer) computed ahead for this round


@dataclass(frozen=True)
class TerminationAnswer:
    key: Key
    subtask: tuple[int, int] | None  # the subtask in force (None: none yet)
    probability: float
    terminated: bool


@dataclass(frozen=True)
class ActionAnswer:
    key: Key
    action: int
    probability: float
    distribution: Any = ()  # the policy's whole distribution, or ()


class Reply(NamedTuple):
    """What an input asks the node to publish: new `terminations` and `actions` (the actions go first: the
    round waits for them); `resend`: the round's answers again (the message held only copies of what was
    answered); `new_round`: observations were accepted (the round's earlier answers are over)."""
    terminations: list[TerminationAnswer]
    actions: list[ActionAnswer]
    resend: bool = False
    new_round: bool = False


class SubtaskRounds:
    """`policy_for(world)` gives the policy of a world's observations (or raises Rejected); `ignored` counts
    what is not used; `logger` (.info: a node's) hears which env run is followed; `compute_ahead`: work for the
    subtask in force while the meta controller decides."""

    def __init__(self, policy_for: Callable, ignored: Ignored, logger, *, compute_ahead: bool):
        self.policy_for, self.ignored = policy_for, ignored
        self.policy = policy_for("original")
        self.spec = SPEC_2D  # the world of the observations followed: what the answers' ids name
        self.compute_ahead = compute_ahead
        self.followed = Followed(ignored, SubtaskEpisode, self._on_new_run, logger.info)
        self.early = EarlyAnswers(self.followed, ignored, KEEP_EARLY)  # subtasks before their round
        self.round_actions: list[ActionAnswer] = []  # this round's, for a re-send
        self.round_terminations: list[TerminationAnswer] = []
        self.time = {name: LatencyStats() for name in ("termination", "action", "action_ahead")}
        self.episodes = self.ahead_hits = self.ahead_misses = 0
        self.last: tuple[tuple[int, int], int] | None = None  # (subtask, action) answered last

    def _on_new_run(self) -> None:
        self.early.clear()  # subtasks of the run followed before

    def _world_of(self, seen: Seen) -> None:
        self.policy = self.policy_for(seen.world)
        self.spec = world_spec(seen.world)

    # ------------------------------------------------------------------ inputs
    def on_observations(self, seen: list[Seen], topic: str) -> Reply:
        """An Observation (a list of one) or an ObservationBatch's elements: each answered with the
        termination of the subtask in force (and the action, for a subtask that came first)."""
        accepted, copies = self.followed.accept(seen, topic, self._world_of)
        if not accepted:
            return Reply([], [], resend=copies and bool(self.round_terminations or self.round_actions))
        for episode, _, observation in accepted:
            self.episodes += episode.new
            if episode.new:
                episode.previous, episode.previous_action, episode.subtask = observation, -1, None
            else:
                episode.previous = episode.observation
                episode.previous_action = -1 if episode.action is None else episode.action
            episode.observation, episode.action, episode.ahead = observation, None, None
            episode.silent = episode.new and episode.joined_late
        self.early.drop_passed(topic.replace("observation", "subtask"))
        live = [episode for episode, _, _ in accepted if not episode.silent]
        self.round_terminations = self._terminations(live)
        self.round_actions = self._act([(e, self.early.pop(e.current)) for e in live if e.current in self.early])
        self._work_ahead([e for e in live if e.action is None and e.subtask is not None])
        return Reply(self.round_terminations, self.round_actions, new_round=True)

    def on_subtasks(self, subtasks: list[tuple[Key, tuple[int, int]]], topic: str) -> Reply:
        """SubtaskArguments (a list of one) or a SubtaskArgumentsBatch's elements, as (key, (verb, target)):
        each answered with an action, or kept for its round when it came before its observation."""
        followed, ready, resend = self.followed, [], False
        for key, subtask in subtasks:
            episode = followed.get(key[0])
            current = episode.current if episode is not None else None
            if self.early.is_early(key):
                self.early.keep(key, subtask, topic)
                continue
            answered = episode is not None and (episode.action is not None or any(e is episode for e, _ in ready))
            kind = classify_answer(key, current, answered=answered)
            if kind == "ok" and episode.silent:
                episode.subtask = subtask  # what its predecessor acted on: in force from the next round
            elif kind == "ok":
                ready.append((episode, subtask))
            else:
                self.ignored(topic, kind, f"episode {key[0]} step {key[1]} (current: {current})")
                resend |= kind == "duplicate" and key == current
        actions = self._act(ready)
        self.round_actions += actions
        return Reply([], actions, resend=resend and not actions)

    # ------------------------------------------------------------------ answers
    @staticmethod
    def _subtask_arrays(subtasks) -> tuple[np.ndarray, np.ndarray]:
        """verb, target [n] int64 (-1 where no subtask is in force)."""
        verb = np.array([-1 if g is None else g[0] for g in subtasks], dtype=np.int64)
        target = np.array([-1 if g is None else g[1] for g in subtasks], dtype=np.int64)
        return verb, target

    def _terminations(self, episodes: list[SubtaskEpisode]) -> list[TerminationAnswer]:
        """The termination of each episode's subtask in force, one policy pass for all."""
        if not episodes:
            return []
        verb, target = self._subtask_arrays([e.subtask for e in episodes])
        probability = np.zeros(len(episodes))
        terminated = np.zeros(len(episodes), dtype=bool)
        if (verb >= 0).any():
            t0 = time.perf_counter()
            probability, terminated = self.policy.termination(
                [e.previous for e in episodes], [e.observation for e in episodes],
                np.array([e.previous_action for e in episodes], dtype=np.int64), verb, target)
            self.time["termination"].add(time.perf_counter() - t0)
        return [TerminationAnswer(e.current, e.subtask, float(probability[k]), bool(terminated[k]))
                for k, e in enumerate(episodes)]

    def _work_ahead(self, episodes: list[SubtaskEpisode]) -> None:
        """While the meta controller decides: the action for the subtask in force (a deterministic policy),
        or the pure part of it (a sampling policy's forward pass)."""
        prepare = getattr(self.policy, "prepare", None)
        if not (self.compute_ahead and episodes and (self.policy.deterministic or prepare is not None)):
            return
        t0 = time.perf_counter()
        verb, target = self._subtask_arrays([e.subtask for e in episodes])
        prev, obs = [e.previous for e in episodes], [e.observation for e in episodes]
        if self.policy.deterministic:
            for episode, answer in zip(episodes, self._action_answers(episodes, prev, obs, verb, target)):
                episode.ahead = (episode.subtask, answer)
        else:
            prepare(prev, obs, verb, target)
        self.time["action_ahead"].add(time.perf_counter() - t0)

    def _act(self, ready: list[tuple[SubtaskEpisode, tuple[int, int]]]) -> list[ActionAnswer]:
        """Actions for (episode, subtask) pairs: the one computed ahead where it was for that subtask, one
        policy pass for the others."""
        answers, rest = {}, []
        for episode, subtask in ready:
            ahead, episode.ahead = episode.ahead, None
            if ahead is not None and ahead[0] == subtask:
                answers[episode.number] = ahead[1]
                self.ahead_hits += 1
            else:
                rest.append((episode, subtask))
                self.ahead_misses += ahead is not None
        if rest:
            t0 = time.perf_counter()
            episodes = [e for e, _ in rest]
            verb, target = self._subtask_arrays([g for _, g in rest])
            fresh = self._action_answers(episodes, [e.previous for e in episodes],
                                         [e.observation for e in episodes], verb, target)
            answers.update((e.number, a) for e, a in zip(episodes, fresh))
            self.time["action"].add(time.perf_counter() - t0)
        out = []
        for episode, subtask in ready:
            answer = answers[episode.number]
            episode.subtask, episode.action = subtask, answer.action
            self.last = (subtask, answer.action)
            out.append(answer)
        return out

    def _action_answers(self, episodes, prev, obs, verb, target) -> list[ActionAnswer]:
        action, probability, distributions = self.policy.act(prev, obs, verb, target)
        return [ActionAnswer(e.current, int(action[k]), float(probability[k]),
                             () if distributions is None else distributions[k]) for k, e in enumerate(episodes)]
