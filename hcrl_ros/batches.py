"""The batched rounds' messages as arrays (docs/design.md §2, "Batched rounds"): which fields of an
ObservationBatch, TerminationBatch, SubtaskArgumentsBatch or ActionBatch are the message's, which hold one
value per element, and how a message is split into its elements and packed from them.

An element is what the single protocol's message of the same name says (an Observation, a Termination, ...):
`split_batch` gives each element as a `BatchElement` with that message's field names, so the checks and
readers written for the single messages (hcrl_ros.ros.convert, hcrl_ros.bags) take it as they are.
`pack_batch` fills a batch message from single messages (or elements). Works on rclpy messages and on the
messages the bag readers decode (rosbags: NumPy arrays); no rclpy here.
"""
from __future__ import annotations

import array
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np


class BatchShapeError(ValueError):
    """A batch message whose per-element arrays disagree in length; str() is the one-line reason."""


class BatchElement(SimpleNamespace):
    """One element of a batch message, with the field names of its single message."""


# What an ObservationBatch element has that the batch does not carry (its worlds are 2D: no pose, no image).
_NO_CAMERA = SimpleNamespace(height=0, width=0, encoding="", step=0, data=b"")


@dataclass(frozen=True)
class BatchLayout:
    type_name: str                       # e.g. "hcrl_msgs/msg/ObservationBatch"
    element_type: str                    # the single message an element is, e.g. "hcrl_msgs/msg/Observation"
    columns: tuple[str, ...]             # one value per element (the first is the episode)
    shared: tuple[str, ...] = ()         # the message's fields that every element takes as its own
    flat: str | None = None              # a per-element array stored end to end ...
    flat_lengths: str | None = None      # ... element k's length in this column (else the same for all)
    constants: dict = field(default_factory=dict)  # element fields the batch does not carry

    def split(self, msg) -> list[BatchElement]:
        """The elements of `msg`, in order (BatchShapeError if its arrays disagree)."""
        try:
            columns = [_values(getattr(msg, name)) for name in self.columns]
        except AttributeError:  # e.g. a bag's own definition of the nested layout (before 2026-12-22)
            missing = next(name for name in self.columns if not hasattr(msg, name))
            raise BatchShapeError(f"{self.short_name}: no {missing} array (a definition other than this "
                                  "layout's: a batch of elements from before the arrays?)") from None
        n = len(columns[0])
        for name, values in zip(self.columns, columns):
            if len(values) != n:
                raise BatchShapeError(f"{self.short_name}: {name} has {len(values)} elements, "
                                      f"{self.columns[0]} has {n}")
        common = {name: getattr(msg, name) for name in self.shared}
        common.update(self.constants, header=msg.header)
        elements = [BatchElement(**common, **dict(zip(self.columns, row))) for row in zip(*columns)]
        if self.flat is not None:
            for e, part in zip(elements, self._flat_parts(msg, n)):
                setattr(e, self.flat, part)
        return elements

    def _flat_parts(self, msg, n: int) -> list:
        flat = getattr(msg, self.flat)
        # uint8[] decodes to bytes in some readers (mcap_ros2), to array.array (rclpy) or NumPy (rosbags) in others
        flat = np.frombuffer(flat, np.uint8) if isinstance(flat, (bytes, bytearray)) else np.asarray(flat)
        if self.flat_lengths is not None:
            lengths = np.asarray(_values(getattr(msg, self.flat_lengths)), dtype=np.int64)
            if lengths.sum() != flat.size:
                raise BatchShapeError(f"{self.short_name}: {self.flat} has {flat.size} entries, "
                                      f"{self.flat_lengths} adds up to {int(lengths.sum())}")
            ends = np.cumsum(lengths)
            return [flat[end - size:end] for end, size in zip(ends.tolist(), lengths.tolist())]
        if n == 0 or flat.size % n:
            if flat.size:
                raise BatchShapeError(f"{self.short_name}: {self.flat} has {flat.size} entries, not a multiple of "
                                      f"the {n} elements")
            return [flat] * n
        return list(flat.reshape(n, -1))

    def pack(self, msg, elements, **shared):
        """Fill `msg` (a batch message) with `elements` (single messages or BatchElements) and the message's
        own fields `shared`; returns it."""
        for name in self.columns:
            setattr(msg, name, [getattr(e, name) for e in elements])
        if self.flat is not None:
            parts = [np.asarray(getattr(e, self.flat)) for e in elements]
            code = "B" if self.flat == "grid" else "f"
            flat = np.concatenate(parts).astype(np.dtype(code), copy=False) if parts else np.zeros(0, np.dtype(code))
            setattr(msg, self.flat, array.array(code, flat.tobytes()))
            if self.flat_lengths is not None:
                setattr(msg, self.flat_lengths, [len(p) for p in parts])
        for name, value in shared.items():
            setattr(msg, name, value)
        return msg

    @property
    def short_name(self) -> str:
        return self.type_name.rsplit("/", 1)[-1]


def _values(field_value) -> list:
    """A message's array field as a list of Python values (rclpy: array.array or list; rosbags: NumPy)."""
    return field_value.tolist() if hasattr(field_value, "tolist") else list(field_value)


OBSERVATION_BATCH = BatchLayout(
    "hcrl_msgs/msg/ObservationBatch", "hcrl_msgs/msg/Observation",
    ("episode", "step", "map_size", "agent_row", "agent_col", "reward", "episode_return", "done", "success",
     "instructions_completed", "num_instructions", "current_instruction", "current_instruction_text",
     "instructions_digest"),
    shared=("run_id", "world", "channels", "height", "width"), flat="grid",
    constants={"agent_yaw": 0, "agent_pitch": 0, "camera": _NO_CAMERA})
TERMINATION_BATCH = BatchLayout(
    "hcrl_msgs/msg/TerminationBatch", "hcrl_msgs/msg/Termination",
    ("episode", "step", "in_force", "verb", "verb_name", "target", "target_name", "probability", "terminated"))
SUBTASK_BATCH = BatchLayout(
    "hcrl_msgs/msg/SubtaskArgumentsBatch", "hcrl_msgs/msg/SubtaskArguments",
    ("episode", "step", "verb", "verb_name", "target", "target_name", "pointer", "update", "update_probability",
     "shift", "instruction_text"),
    flat="pointer_distribution", flat_lengths="pointer_distribution_length")
ACTION_BATCH = BatchLayout(
    "hcrl_msgs/msg/ActionBatch", "hcrl_msgs/msg/Action",
    ("episode", "step", "action", "action_name", "probability"), flat="probabilities")

BATCH_LAYOUTS = {layout.type_name: layout for layout in (OBSERVATION_BATCH, TERMINATION_BATCH, SUBTASK_BATCH,
                                                          ACTION_BATCH)}

__all__ = ["ACTION_BATCH", "BATCH_LAYOUTS", "OBSERVATION_BATCH", "SUBTASK_BATCH", "TERMINATION_BATCH",
           "BatchElement", "BatchLayout", "BatchShapeError"]
