"""The episodes a controller follows: one at a time from a single env, B at a time from a batched one
(docs/design.md §2, "Batched rounds"). The single protocol is a batch of one: the same rules decide which
observation starts an episode's next round, which episode it joins, and when an episode is over.

Every observation carries the run id its env drew at start. A controller follows the run of the observations:
one with a run id other than the run followed so far (an env restarted) starts afresh, as a controller that has
just started does (it joins at that observation, at whatever step it is).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from hcrl_ros.protocol import ID_HEX_DIGITS, ObservationInfo, is_hex_id
from hcrl_ros.rounds.keys import Ignored, Key, classify_next, is_next_round
from hcrl_ros.rounds.spec import Rejected


@dataclass
class Seen:
    """An observation as a node hands it to the core: its scalar fields, and `decode()`, which gives what the
    policy reads (a grid, an Observation3D) or raises Rejected. Decoded only once the key is accepted."""
    info: ObservationInfo
    world: str
    decode: Callable[[], Any]

    @property
    def key(self) -> Key:
        return (self.info.episode, self.info.step)


@dataclass
class Episode:
    """A controller's state of one episode it follows; each controller's core adds its own fields."""
    number: int
    slot: int                     # the policy's row for it while it runs (the lowest free one)
    current: Key | None = None    # the round it is in
    digest: str = ""              # its instruction list's (the observations name it)
    joined_late: bool = False     # first heard after its step 0: what earlier steps carried is unknown
    new: bool = True              # no round of it handled yet


class Followed:
    """The episodes of the env run followed, by episode number, with the rules of which observation starts a
    round (`accept`). `make(number, slot)` makes a controller's Episode; `world_of(seen)` is called for each
    accepted observation (it sets the policy of its world, or raises Rejected); `log(text)` says which run
    is followed when that changes."""

    def __init__(self, ignored: Ignored, make: Callable[[int, int], Episode], on_new_run: Callable[[], None],
                 log: Callable[[str], None]):
        self.ignored, self.make, self.on_new_run, self.log = ignored, make, on_new_run, log
        self.by_number: dict[int, Episode] = {}
        self.run_id: str | None = None
        self.run_changes = 0   # times the observations' run id changed (an env restarted)
        self.max_episode = -1  # the highest episode seen in this run (the env numbers them in order)
        self.widest = 0        # the most episodes followed at once (the env's batch)
        self._free: list[int] = []
        self._slots = 0

    def __len__(self):
        return len(self.by_number)

    def get(self, number: int) -> Episode | None:
        return self.by_number.get(number)

    def where(self) -> str:
        """'episode E step S' of the latest round in flight (a status line's), or 'episode - step -'."""
        current = max((e.current for e in self.by_number.values()), default=None)
        return f"episode {current[0]} step {current[1]}" if current else "episode - step -"

    def _open(self, number: int, step: int) -> Episode:
        if self._free:
            slot = self._free.pop()
        else:
            slot, self._slots = self._slots, self._slots + 1
        episode = self.by_number[number] = self.make(number, slot)
        episode.joined_late = step > 0
        self.max_episode = max(self.max_episode, number)
        self.widest = max(self.widest, len(self.by_number))
        return episode

    def close(self, number: int) -> None:
        episode = self.by_number.pop(number, None)
        if episode is not None:
            self._free.append(episode.slot)
            self._free.sort(reverse=True)

    def _follow(self, run_id: str, key: Key) -> None:
        """Observations of another env run (a restarted env): forget the run followed so far."""
        was = f" (was run {self.run_id})" if self.run_id is not None else ""
        self.log(f"following env run {run_id} from episode {key[0]} step {key[1]}{was}")
        self.run_changes += self.run_id is not None
        self.run_id = run_id
        self.by_number.clear()
        self._free, self._slots, self.max_episode = [], 0, -1
        self.on_new_run()

    def _check(self, seen: Seen, episode: Episode | None, world_of) -> tuple[str, Any]:
        """('ok', what the policy reads) for an observation that starts its episode's next round, else
        (kind, detail)."""
        key, info = seen.key, seen.info
        at = f"episode {key[0]} step {key[1]}"
        for what, value in (("run_id", info.run_id), ("instructions_digest", info.instructions_digest)):
            if not is_hex_id(value):
                return "invalid", f"{at}: observation {what} {value[:40]!r} is not {ID_HEX_DIGITS} lowercase hex digits"
        if info.run_id != self.run_id:
            kind = "ok"  # joining a run (the first observation heard, or an env restarted)
        elif episode is not None:
            kind = classify_next(key, episode.current)
            if kind == "ok" and info.instructions_digest != episode.digest:  # an episode keeps its list
                return "mismatched", f"{at}: digest {info.instructions_digest}, the episode's is {episode.digest}"
        elif key[1] == 0 and key[0] > self.max_episode:
            kind = "ok"
        else:
            kind = "stale" if key[0] <= self.max_episode else "out_of_order"
        if kind != "ok":
            return kind, f"{at} (current: {episode.current if episode is not None else None})"
        try:
            world_of(seen)
            return "ok", seen.decode()
        except Rejected as err:
            return "invalid", f"{at}: {err}"

    def accept(self, seen_list: list[Seen], topic: str,
               world_of: Callable[[Seen], None]) -> tuple[list[tuple], bool]:
        """(accepted, copies): [(episode, info, what the policy reads)] of the observations that start their
        episode's next round (the Episode opened for a new episode, its `current` set), and whether the message
        only held copies of rounds already accepted (the env re-sent it: a peer may have missed our answers).
        The episodes that ended are closed: at a terminal observation (which starts no round), or when an
        accepted message no longer shows them (aborted by the env)."""
        accepted, ended, shown, copies = [], [], set(), False
        for seen in seen_list:
            key, info = seen.key, seen.info
            episode = self.by_number.get(key[0]) if info.run_id == self.run_id else None
            kind, value = self._check(seen, episode, world_of)
            shown.add(key[0])
            if kind != "ok":
                self.ignored(topic, kind, value)
                copies |= kind == "duplicate"
                continue
            if info.done:  # (of another run: nothing to close, and no round to join)
                if episode is not None:
                    ended.append(episode)
                continue
            if info.run_id != self.run_id:
                self._follow(info.run_id, key)
                accepted, ended, shown = [], [], {key[0]}
            if episode is None:
                episode = self._open(key[0], key[1])
            else:
                episode.new = False
            episode.current, episode.digest = key, info.instructions_digest
            accepted.append((episode, info, value))
        if accepted:  # episodes an accepted message no longer shows: aborted by the env
            ended += [e for number, e in self.by_number.items() if number not in shown and e not in ended]
        for episode in ended:
            self.close(episode.number)
        return accepted, copies and not accepted


class EarlyAnswers:
    """Answers that came before the observation of their round (topics are not ordered: a termination before
    the meta controller's s_t, a subtask before the subtask controller's), kept by key for that round: at most
    `per_episode` for each episode in flight; one whose round passes (its episode went on or ended) is dropped
    as stale. `rows`: the largest env batch expected (its first round's episodes may be answered early too)."""

    def __init__(self, followed: Followed, ignored: Ignored, per_episode: int, rows: int = 1):
        self.followed, self.ignored, self.per_episode, self.rows = followed, ignored, per_episode, rows
        self.kept: dict[Key, Any] = {}

    def __contains__(self, key: Key) -> bool:
        return key in self.kept

    def __len__(self):
        return len(self.kept)

    def pop(self, key: Key, default=None):
        return self.kept.pop(key, default)

    def clear(self) -> None:
        self.kept.clear()

    def is_early(self, key: Key) -> bool:
        """Whether `key` is the round right after its episode's current one, or step 0 of an episode that may
        start next (the env numbers episodes as they start, at most one a row: `rows` of the largest batch
        expected, or seen)."""
        episode, followed = self.followed.get(key[0]), self.followed
        if episode is not None:
            return is_next_round(key, episode.current)
        rows = max(self.rows, followed.widest)
        return key[1] == 0 and followed.max_episode < key[0] <= followed.max_episode + rows

    def keep(self, key: Key, value, topic: str) -> None:
        if key in self.kept:
            self.ignored(topic, "duplicate", f"episode {key[0]} step {key[1]} (early)")
        elif len(self.kept) >= self.per_episode * max(1, len(self.followed)):
            self.ignored(topic, "out_of_order", f"episode {key[0]} step {key[1]} (too many early)")
        else:
            self.kept[key] = value

    def drop_passed(self, topic: str) -> None:
        """Drop what was kept for rounds that never came."""
        followed = self.followed
        for key in list(self.kept):
            episode = followed.get(key[0])
            if (episode is not None and key < episode.current) or (episode is None and key[0] < followed.max_episode):
                del self.kept[key]
                self.ignored(topic, "stale", f"episode {key[0]} step {key[1]} (kept early; round passed)")
