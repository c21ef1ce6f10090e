"""Subtasks, instructions and the paper's task splits (Tables 6, 7 and 8) as data.

A subtask is a pair (verb id, object id). An instruction is a pair (kind id, object id) whose text is, e.g.,
"Pick up all milk". Instruction lists are sampled per split; `parse_instruction` turns text back into ids and
names the offending word when it cannot.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .objects import NUM_OBJECTS, NUM_VERBS, OBJECT_ID, OBJECTS, PICK_UP, TRANSFORM, VERBS, VISIT

# ---------------------------------------------------------------- instructions
INSTRUCTION_KINDS: tuple[str, ...] = ("visit", "pick_up", "transform", "pick_up_all", "transform_all")
KIND_ID: dict[str, int] = {name: i for i, name in enumerate(INSTRUCTION_KINDS)}
NUM_KINDS = len(INSTRUCTION_KINDS)
KIND_TEXT: tuple[str, ...] = ("Visit", "Pick up", "Transform", "Pick up all", "Transform all")
# The subtask verb each instruction kind repeats ("Pick up all X" repeats [pick_up, X]).
KIND_VERB = np.array([VISIT, PICK_UP, TRANSFORM, PICK_UP, TRANSFORM], dtype=np.int64)
KIND_IS_ALL = np.array([False, False, False, True, True])


@dataclass(frozen=True, order=True)
class Instruction:
    kind: int
    obj: int

    def __post_init__(self):
        if not 0 <= self.kind < NUM_KINDS:
            raise ValueError(f"instruction kind id {self.kind} out of range 0..{NUM_KINDS - 1}")
        if not 0 <= self.obj < NUM_OBJECTS:
            raise ValueError(f"object id {self.obj} out of range 0..{NUM_OBJECTS - 1}")

    @property
    def text(self) -> str:
        return f"{KIND_TEXT[self.kind]} {OBJECTS[self.obj]}"

    @property
    def is_all(self) -> bool:
        return bool(KIND_IS_ALL[self.kind])

    @property
    def subtask(self) -> tuple[int, int]:
        return int(KIND_VERB[self.kind]), self.obj

    def __str__(self) -> str:
        return self.text


def split_instruction(text: str, heads: tuple[str, ...], noun: str, known) -> tuple[int, str]:
    """(index of the head in `heads`, e.g. 'Pick up all', that `text` starts with; the one word after it, one of
    `known` `noun`s): the two parts of an instruction of either world. Case and extra spaces are ignored."""
    words = text.lower().replace("_", " ").split()
    if not words:
        raise ValueError("empty instruction")
    # the longest heads first: "Pick up all X" is not "Pick up" with the object "all X"
    for i in sorted(range(len(heads)), key=lambda k: -len(heads[k].split())):
        head = heads[i].lower().split()
        if words[: len(head)] == head:
            rest = words[len(head):]
            if len(rest) != 1:
                raise ValueError(
                    f"instruction {text!r}: expected one {noun} after {heads[i]!r}, got {' '.join(rest)!r}")
            if rest[0] not in known:
                raise ValueError(f"instruction {text!r}: unknown {noun} {rest[0]!r} (known: {', '.join(known)})")
            return i, rest[0]
    raise ValueError(f"instruction {text!r}: unknown verb {words[0]!r} "
                     f"(expected one of: {', '.join(heads)})")


def split_instruction_list(text: str) -> list[str]:
    """The instructions of a list, separated by ';' or newlines."""
    parts = [p.strip() for p in text.replace("\n", ";").split(";")]
    parts = [p for p in parts if p]
    if not parts:
        raise ValueError("empty instruction list")
    return parts


def parse_instruction(text: str) -> Instruction:
    """'Pick up all milk' -> Instruction(pick_up_all, milk). Case and extra spaces are ignored."""
    kind, obj = split_instruction(text, KIND_TEXT, "object", OBJECTS)
    return Instruction(kind, OBJECT_ID[obj])


def parse_instruction_list(text: str) -> list[Instruction]:
    """Instructions separated by ';' or newlines, e.g. 'Visit cow; Pick up all milk'."""
    return [parse_instruction(p) for p in split_instruction_list(text)]


# ---------------------------------------------------------------- Table 6: subtasks
def _subtasks(table: dict[str, str], letters: str) -> frozenset[tuple[int, int]]:
    verb_of = dict(zip(letters, range(len(letters))))
    return frozenset((verb_of[c], OBJECT_ID[name]) for name, cols in table.items() for c in cols)


# Letters: V = visit, P = pick up, T = transform.
_SEEN_SUBTASKS = {
    "cow": "VT", "enemy": "VT", "pig": "VT", "rock": "VT", "tree": "VT",
    "candy": "VP", "diamond": "VP", "milk": "VP", "pork": "VP", "wood": "VP",
    "box": "PT", "duck": "PT", "egg": "PT", "heart": "PT", "stone": "PT",
}
_VALIDATION_SUBTASKS = {"cow": "V", "pig": "T", "rock": "P", "candy": "P", "wood": "T", "box": "V"}

ALL_SUBTASKS: tuple[tuple[int, int], ...] = tuple((v, o) for v in range(NUM_VERBS) for o in range(NUM_OBJECTS))
SEEN_SUBTASKS: tuple[tuple[int, int], ...] = tuple(sorted(_subtasks(_SEEN_SUBTASKS, "VPT")))
VALIDATION_SUBTASKS: tuple[tuple[int, int], ...] = tuple(sorted(_subtasks(_VALIDATION_SUBTASKS, "VPT")))
UNSEEN_SUBTASKS: tuple[tuple[int, int], ...] = tuple(s for s in ALL_SUBTASKS if s not in set(SEEN_SUBTASKS))
SUBTASK_SETS: dict[str, tuple[tuple[int, int], ...]] = {
    "seen": SEEN_SUBTASKS, "validation": VALIDATION_SUBTASKS, "unseen": UNSEEN_SUBTASKS, "all": ALL_SUBTASKS,
}


def subtask_name(verb: int, obj: int) -> str:
    return f"[{TABLE4_VERBS[verb]}, {OBJECTS[obj]}]"


# ---------------------------------------------------------------- Appendix B / Table 4: `Interact with X`
# An opt-in fourth verb (the default world, the shipped models and the messages keep three): [interact, X]
# is done by the event of [pick_up, X] for X of group A and of [transform, X] for X of group B. The paper
# does not give its groups; ours (docs/design.md §3): B = what `transform` turns into something (the six
# sources of TRANSFORMS) and the enemy (transforming it is the world's reward), A = the eight others (goods
# one collects). Both actions act on every object (transform removes the ones it turns into nothing).
INTERACT = NUM_VERBS
TABLE4_VERBS: tuple[str, ...] = VERBS + ("interact",)
TABLE4_NUM_VERBS = len(TABLE4_VERBS)
INTERACT_GROUPS: dict[str, tuple[str, ...]] = {
    "A": ("candy", "diamond", "milk", "pork", "wood", "egg", "heart", "stone"),
    "B": ("cow", "enemy", "pig", "rock", "tree", "box", "duck"),
}
# The `Interact with X` subtasks seen in training, half of each group (rounded up); the others are Unseen.
_INTERACT_TRAIN_OBJECTS = ("candy", "milk", "wood", "heart", "cow", "enemy", "rock", "duck")
INTERACT_GROUP = np.array([0 if o in INTERACT_GROUPS["A"] else 1 for o in OBJECTS], dtype=np.int64)
# INTERACT_AS[object id]: the verb whose event does [interact, object].
INTERACT_AS = np.where(INTERACT_GROUP == 0, PICK_UP, TRANSFORM).astype(np.int64)
_INTERACT = tuple((INTERACT, o) for o in range(NUM_OBJECTS))
TABLE4_SUBTASK_SETS: dict[str, tuple[tuple[int, int], ...]] = {
    # the paper: "the agent observes all target objects for the original subtasks"
    "table4_train": ALL_SUBTASKS + tuple(s for s in _INTERACT if OBJECTS[s[1]] in _INTERACT_TRAIN_OBJECTS),
    "table4_unseen": tuple(s for s in _INTERACT if OBJECTS[s[1]] not in _INTERACT_TRAIN_OBJECTS),
    "table4_all": ALL_SUBTASKS + _INTERACT,  # the analogy sampler's universe
}


def world_verb(verb, obj) -> np.ndarray:
    """The verb whose event accomplishes subtask (verb, obj) ([B] arrays): `verb`, or for [interact, X] the
    verb of X's group. What the world, its termination oracle and the subtask expert act on."""
    verb, obj = np.asarray(verb, dtype=np.int64), np.asarray(obj, dtype=np.int64)
    return np.where(verb == INTERACT, INTERACT_AS[obj], verb)


def same_interact_group(v1: int, v2: int, o1: int, o2: int) -> bool:
    """Table 4's prior knowledge for the analogy regularizer (`AnalogyRegularizer(allow=...)`): only the
    parallelograms between two objects of the same group."""
    return bool(INTERACT_GROUP[o1] == INTERACT_GROUP[o2])


# ---------------------------------------------------------------- Table 7: instructions
def _instructions(table: dict[str, str]) -> tuple[Instruction, ...]:
    # Letters: V visit, P pick up, T transform, A pick up all, B transform all.
    kind_of = {"V": 0, "P": 1, "T": 2, "A": 3, "B": 4}
    return tuple(sorted(Instruction(kind_of[c], OBJECT_ID[name]) for name, cols in table.items() for c in cols))


INSTRUCTION_OBJECTS: tuple[str, ...] = tuple(o for o in OBJECTS if o != "enemy")  # Table 7 has no enemy
ALL_INSTRUCTIONS: tuple[Instruction, ...] = tuple(
    sorted(Instruction(k, OBJECT_ID[o]) for k in range(NUM_KINDS) for o in INSTRUCTION_OBJECTS))
SEEN_INSTRUCTIONS = _instructions({
    "cow": "VTB", "pig": "VTB", "rock": "VTB", "tree": "VTB",
    "candy": "VPA", "diamond": "VPA", "milk": "VPA", "pork": "VPA", "wood": "VPA",
    "box": "PTAB", "duck": "PTAB", "egg": "PTAB", "heart": "PTAB", "stone": "PTAB",
})
VALIDATION_INSTRUCTIONS = _instructions({
    "cow": "V", "pig": "T", "rock": "PA", "candy": "P", "diamond": "A", "milk": "B", "wood": "T", "box": "V",
    "duck": "B",
})
UNSEEN_INSTRUCTIONS: tuple[Instruction, ...] = tuple(i for i in ALL_INSTRUCTIONS if i not in set(SEEN_INSTRUCTIONS))


# ---------------------------------------------------------------- Table 8: splits
@dataclass(frozen=True)
class Split:
    name: str
    instructions: tuple[Instruction, ...]
    max_instructions: int  # Table 8's "max num of instructions"; evaluation uses this many by default
    max_steps: int

    def step_limit(self, length: int) -> int:
        """The step limit of lists of `length` instructions: Table 8's up to the split's maximum length, beyond
        it the split's budget per instruction times the length, rounded up (docs/design.md §3)."""
        if length <= self.max_instructions:
            return self.max_steps
        return -(-self.max_steps * length // self.max_instructions)

    def sample_lists(self, rng: np.random.Generator, count: int, length: int | None = None) -> np.ndarray:
        """[count, length, 2] int64 array of (kind, object) drawn uniformly with replacement."""
        length = self.max_instructions if length is None else length
        if not 1 <= length <= self.max_instructions:
            raise ValueError(f"split {self.name!r}: length {length} outside 1..{self.max_instructions}")
        table = np.array([(i.kind, i.obj) for i in self.instructions], dtype=np.int64)
        return table[rng.integers(0, len(table), size=(count, length))]


def _without_all(instructions):
    return tuple(i for i in instructions if not i.is_all)


SPLITS: dict[str, Split] = {s.name: s for s in (
    Split("train", SEEN_INSTRUCTIONS, 4, 60),
    Split("validation", VALIDATION_INSTRUCTIONS, 7, 90),
    Split("test1", SEEN_INSTRUCTIONS, 20, 250),
    Split("test2", UNSEEN_INSTRUCTIONS, 20, 250),
    Split("test3", _without_all(SEEN_INSTRUCTIONS), 20, 200),
    Split("test4", _without_all(UNSEEN_INSTRUCTIONS), 20, 200),
)}
MAX_INSTRUCTIONS = max(s.max_instructions for s in SPLITS.values())  # the longest list of any split (Table 8)
# The longest list the world takes, drawn or given (docs/design.md §3): Test #1's lists of 60 can no longer be
# drawn solvable (their `all` instructions wipe out every object type), and 50 lists' objects fit on the map.
MAX_LIST_LENGTH = 50


def get_split(name: str) -> Split:
    try:
        return SPLITS[name]
    except KeyError:
        raise ValueError(f"unknown split {name!r} (known: {', '.join(SPLITS)})") from None
