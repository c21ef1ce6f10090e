"""How a round message's key (episode, step) stands to the round a party is in, and the counts of the messages
it ignores and the time its work takes (docs/design.md §2, "Round protocol").

  ok           the message it waits for
  duplicate    the key it already handled (a second copy)
  stale        an older key (an earlier step or episode)
  out_of_order a key further ahead than the next one expected (a skipped step, a future episode's step > 0)
  invalid      an id out of range or a malformed field
  mismatched   an instruction list that is not the one the env's observations name (another run id or digest)
"""
from __future__ import annotations

from collections import defaultdict
from typing import Callable

Key = tuple[int, int]  # (episode, step)
IGNORED_KINDS = ("stale", "duplicate", "out_of_order", "invalid", "mismatched")


def classify_next(key: Key, current: Key | None) -> str:
    """Classify a key that starts a round (an observation's) against the current round's key.
    ok: the next step of this episode, or step 0 of a later episode, or anything when there is no current
    round yet (a party that starts, or restarts, joins at whatever it hears first)."""
    if current is None:
        return "ok"
    if key == current:
        return "duplicate"
    if key < current:
        return "stale"
    e, s = key
    if (e == current[0] and s == current[1] + 1) or (e > current[0] and s == 0):
        return "ok"
    return "out_of_order"


def is_next_round(key: Key, current: Key | None) -> bool:
    """Whether `key` is the round right after `current`: (e, s + 1), or step 0 of the next episode (an answer
    that may come before its observation: topics are not ordered)."""
    return current is not None and classify_next(key, current) == "ok" and key[0] <= current[0] + 1


def classify_answer(key: Key, current: Key | None, answered: bool, last: Key | None = None) -> str:
    """Classify a key that answers the current round (termination, subtask, action): ok only for the
    current round's key, once; `last` is the key of the answer accepted before (a second copy of it is a
    duplicate, not merely stale)."""
    if key == last or (key == current and answered):
        return "duplicate"
    if current is None:
        return "out_of_order"
    if key == current:
        return "ok"
    return "stale" if key < current else "out_of_order"


class Ignored:
    """Counts of ignored messages per 'topic.kind'; the first of each is logged (`log(text)`) with its detail,
    later ones only show in the counts (a node's status line and final statistics)."""

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.counts: dict[str, int] = defaultdict(int)

    def __call__(self, topic: str, kind: str, detail: str) -> None:
        name = f"{topic}.{kind}"
        self.counts[name] += 1
        if self.counts[name] == 1:
            what = "rejected" if kind in ("invalid", "mismatched") else f"ignored {kind.replace('_', '-')}"
            self.log(f"{what} {topic} message: {detail} (logged once; later ones are counted in the status line)")

    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        return ", ".join(f"{k}={v}" for k, v in sorted(self.counts.items())) or "none"


class LatencyStats:
    """Running mean / max of a duration in seconds, reported in microseconds."""
    __slots__ = ("n", "total", "max")

    def __init__(self):
        self.n, self.total, self.max = 0, 0.0, 0.0

    def add(self, seconds: float) -> None:
        self.n += 1
        self.total += seconds
        if seconds > self.max:
            self.max = seconds

    def as_dict(self) -> dict:
        return {"n": self.n, "mean_us": round(1e6 * self.total / self.n, 1) if self.n else None,
                "max_us": round(1e6 * self.max, 1) if self.n else None}
