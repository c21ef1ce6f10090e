"""The meta controller's rounds: subtask arguments g_t from (s_t, the episode's instruction list, the termination
b_t of g_{t-1}), for one episode or a batched env's many (the single protocol is a batch of one).

Instruction lists come on a topic anyone can publish on, in any order against the observations: a list is kept
as a candidate by (run id, episode, digest) until an episode's observations name it, and only that one is used
(docs/design.md §2). A termination may come before its observation (topics are not ordered): it is kept for that
round. An episode is answered once it holds its observation, its list and its termination; a policy that
ignores the termination (`uses_termination` False) with `answer_early` answers without waiting for it.

A controller that joins an episode after its step 0 (it restarted) lacks the state its predecessor carried and
cannot know whether that one answered the round: it stays silent on that round and answers from the next one.
"""
from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

from hcrl_ros.protocol import InstructionList, ObservationInfo, SubtaskDecision, TerminationInfo
from hcrl_ros.rounds.episodes import EarlyAnswers, Episode, Followed, Seen
from hcrl_ros.rounds.keys import Ignored, Key, LatencyStats
from hcrl_ros.rounds.spec import SPEC_2D, subtask_text, world_spec
from hcrl_ros.world.objects import VERBS

KEEP_LISTS = 8   # candidate instruction lists kept per episode in flight, not yet bound to an episode
KEEP_EARLY = 4   # terminations kept per episode in flight that came before their observation


def list_key(lst: InstructionList) -> tuple[str, int, str]:
    """What tells instruction lists apart: (run id, episode, digest)."""
    return lst.run_id, lst.episode, lst.digest


class ListCandidates:
    """Instruction lists heard and not yet bound to an episode, by (run id, episode, digest). The bound is kept
    against a flood of spoofed lists: what goes first is a list of another run than the observations' (kept at
    all only for an env that restarts: its first list may come before its first observation), then the list
    for the furthest episode, then the oldest; the env's real list for the next episode, published just before
    that episode's first observation, is the last to go."""

    def __init__(self, limit: int):
        self.limit = limit
        self.lists: dict[tuple[str, int, str], tuple[int, InstructionList]] = {}  # key -> (arrival, list)
        self._arrival = itertools.count()

    def __len__(self):
        return len(self.lists)

    def __contains__(self, key) -> bool:
        return key in self.lists

    def add(self, lst: InstructionList, run_id: str | None, episode: int | None) -> InstructionList | None:
        """Keep `lst` (the observations followed are of `run_id`, in `episode`); the list given up for the
        bound, if one is (it may be `lst` itself)."""
        self.lists[list_key(lst)] = (next(self._arrival), lst)
        if len(self.lists) <= self.limit:
            return None

        def worth(item):  # higher: keep
            (run, e, _), (arrival, _) = item
            ours = run == run_id
            return ours, -(e - episode) if ours and episode is not None else 0, arrival

        key, (_, dropped) = min(self.lists.items(), key=worth)
        del self.lists[key]
        return dropped

    def bind(self, run_id: str, episode: int, digest: str):
        """At an observation of (run_id, episode) naming `digest`: the episode's list (or None, not heard
        yet), and [(list, kind, reason)] of the lists that this observation rules out: the same run's lists
        for earlier episodes (stale), and every other list for this episode or an earlier one (mismatched)."""
        found, ruled_out = None, []
        for key, (_, lst) in list(self.lists.items()):
            run, e, d = key
            if key == (run_id, episode, digest):
                found = lst
            elif e > episode:
                continue
            elif run == run_id and e < episode:
                ruled_out.append((lst, "stale", f"episode {e} (current episode {episode})"))
            elif run != run_id:
                ruled_out.append((lst, "mismatched", f"episode {e}: run id {run}, the observations' is {run_id}"))
            else:
                ruled_out.append((lst, "mismatched", f"episode {e}: digest {d}, the observations' is {digest}"))
            del self.lists[key]
        return found, ruled_out


@dataclass
class MetaEpisode(Episode):
    observation: Any = None                   # s_t as the policy reads it
    info: ObservationInfo | None = None
    list: InstructionList | None = None       # bound by the observations' digest
    termination: TerminationInfo | None = None
    answered: bool = False
    decided: bool = False                     # the policy has decided for it (its slot carries its state)


@dataclass(frozen=True)
class Answer:
    """A decision to publish, for round `key` (its ids name the world of `MetaRounds.spec`)."""
    key: Key
    decision: SubtaskDecision


class Reply(NamedTuple):
    """What an input asks the node to publish: `answers`, new; `resend`: the round's answers again (the
    message held only copies of what was answered: a peer may have missed it); `new_round`: observations
    were accepted (the round's earlier answers are over)."""
    answers: list[Answer]
    resend: bool = False
    new_round: bool = False


class MetaRounds:
    """`policy_for(world)` gives the policy of a world's observations (or raises Rejected); `ignored` counts what
    is not used; `logger` (.info, .error: a node's) hears which env run is followed and a policy's out-of-range
    decision. Each input returns the answers to publish."""

    def __init__(self, policy_for: Callable, ignored: Ignored, logger, *, answer_early: bool, max_batch: int = 1):
        self.policy_for, self.ignored, self.logger = policy_for, ignored, logger
        self.policy = policy_for("original")
        self.spec = SPEC_2D  # the world of the observations followed: what the answers' ids name
        self.answer_early = answer_early and not self.policy.uses_termination
        self.followed = Followed(ignored, MetaEpisode, self._on_new_run, logger.info)
        self.candidates = ListCandidates(KEEP_LISTS * max_batch)
        self.early = EarlyAnswers(self.followed, ignored, KEEP_EARLY, max_batch)  # terminations before their round
        self.round_answers: list[Answer] = []        # answers since the last accepted observations (re-sent)
        self.decide_time = LatencyStats()            # per decision pass
        self.episodes = 0
        self.last: SubtaskDecision | None = None

    def _on_new_run(self) -> None:
        self.early.clear()  # terminations of the run followed before

    def _world_of(self, seen: Seen) -> None:
        self.policy = self.policy_for(seen.world)
        self.spec = world_spec(seen.world)

    # ------------------------------------------------------------------ inputs
    def on_instructions(self, lst: InstructionList) -> Reply:
        key, followed = list_key(lst), self.followed
        same_run = lst.run_id == followed.run_id
        episode = followed.get(lst.episode) if same_run else None
        if key in self.candidates or (episode is not None and episode.list is not None
                                      and list_key(episode.list) == key):
            self.ignored("instructions", "duplicate", f"episode {lst.episode} (run {lst.run_id}, digest {lst.digest})")
        elif episode is not None and episode.list is None and lst.digest == episode.digest:
            episode.list = lst
            return Reply(self._answer([episode]))
        elif episode is not None:
            self.ignored("instructions", "mismatched", f"episode {lst.episode}: digest {lst.digest}, the "
                                                       f"observations' is {episode.digest}")
        elif same_run and lst.episode <= followed.max_episode:
            self.ignored("instructions", "stale", f"episode {lst.episode} (current episode {followed.max_episode})")
        else:  # not decidable yet: before its episode's observation, or another run's (an env restarting)
            dropped = self.candidates.add(lst, followed.run_id, followed.max_episode if len(followed) else None)
            if dropped is not None:
                self.ignored("instructions", "out_of_order", f"episode {dropped.episode} (run {dropped.run_id}): "
                             f"more than {self.candidates.limit} lists waiting for their episode")
        return Reply([])

    def on_observations(self, seen: list[Seen], topic: str) -> Reply:
        """An Observation (a list of one) or an ObservationBatch's elements, each starting its episode's next
        round or ignored."""
        accepted, copies = self.followed.accept(seen, topic, self._world_of)
        if not accepted:
            return Reply([], resend=copies and bool(self.round_answers))
        self.round_answers = []
        for episode, info, observation in accepted:
            self.episodes += episode.new
            episode.observation, episode.info, episode.answered = observation, info, False
            episode.termination = self.early.pop(episode.current, None)
            if episode.list is None:
                episode.list, ruled_out = self.candidates.bind(self.followed.run_id, episode.number, episode.digest)
                for lst, kind, reason in ruled_out:
                    self.ignored("instructions", kind, reason)
        self.early.drop_passed(topic.replace("observation", "termination"))
        return Reply(self._answer([episode for episode, _, _ in accepted]), new_round=True)

    def on_terminations(self, terminations: list[TerminationInfo], topic: str) -> Reply:
        """A Termination (a list of one) or a TerminationBatch's elements: each kept for its round."""
        followed, touched, resend = self.followed, [], False
        for t in terminations:
            key = (t.episode, t.step)
            episode = followed.get(t.episode)
            current = episode.current if episode is not None else None
            if key == current:
                if episode.termination is not None or (episode.answered and not self.answer_early):
                    self.ignored(topic, "duplicate", f"episode {key[0]} step {key[1]}")
                    resend |= episode.answered
                else:  # (answered already is fine: an early answer does not wait for the termination)
                    episode.termination = t
                    touched.append(episode)
            elif self.early.is_early(key):
                self.early.keep(key, t, topic)
            else:
                kind = ("stale" if current is not None and key < current else
                        "stale" if episode is None and t.episode <= followed.max_episode else "out_of_order")
                self.ignored(topic, kind, f"episode {key[0]} step {key[1]} (current: {current})")
        return Reply(self._answer(touched), resend=resend)

    # ------------------------------------------------------------------ decisions
    def _ready(self, episode: MetaEpisode) -> bool:
        return (episode.observation is not None and not episode.answered and episode.list is not None
                and (episode.termination is not None or self.answer_early)
                and not (episode.new and episode.joined_late))  # its predecessor's round: stay silent

    def _answer(self, episodes: list[MetaEpisode]) -> list[Answer]:
        """Decide, in one policy pass, for each of `episodes` that holds what its round needs."""
        ready = [e for e in episodes if self._ready(e)]
        if not ready:
            return []
        t0 = time.perf_counter()
        decisions = self.policy.decide(
            [e.slot for e in ready], [e.observation for e in ready], [e.info for e in ready],
            [e.list for e in ready], [e.termination or _NO_TERMINATION for e in ready],
            np.array([not e.decided for e in ready]))
        self.decide_time.add(time.perf_counter() - t0)
        for episode in ready:
            episode.decided = True
        answers = []
        for episode, d in zip(ready, decisions):
            if not (0 <= d.verb < len(VERBS) and 0 <= d.target < len(self.spec.targets)):
                self.logger.error(f"policy gave subtask ({d.verb}, {d.target}) out of range")
                continue
            episode.answered, self.last = True, d
            answers.append(Answer(episode.current, d))
        self.round_answers += answers
        return answers

    def waiting_for(self) -> str:
        """What the episodes in flight wait for (the status line)."""
        waiting = {"instructions" if e.list is None else "termination" for e in self.followed.by_number.values()
                   if e.observation is not None and not e.answered and not self._ready(e)}
        return ", ".join(sorted(waiting)) or "-"

    def last_text(self) -> str:
        return (f"subtask {subtask_text(self.last.verb, self.last.target, self.spec)} (instruction "
                f"{self.last.pointer})" if self.last else "subtask none")


# What a policy that decides before the termination sees in its place (it ignores it).
_NO_TERMINATION = TerminationInfo(episode=-1, step=-1, verb=None, target=None, probability=0.0, terminated=False)
