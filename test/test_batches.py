"""The batch messages' arrays (hcrl_ros/batches.py): packed from single messages, serialized, read back and
split, every element is the single message it was packed from; arrays that disagree are refused whole."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

import hcrl_msgs.msg as M
from hcrl_ros import protocol as P
from hcrl_ros.batches import (
    ACTION_BATCH, BATCH_LAYOUTS, OBSERVATION_BATCH, SUBTASK_BATCH, TERMINATION_BATCH, BatchShapeError,
)
from hcrl_ros.ros import convert as C
from hcrl_ros.world.world import BatchedWorld, WorldConfig

RUN = "0123456789abcdef"


def _observations(n=3, seed=1):
    world = BatchedWorld(n, WorldConfig(split="train"), seed)
    world.reset()
    out = []
    for i in range(n):
        instr = world.instruction_list(i)
        info = P.ObservationInfo(10 + i, i, int(world.map_size[i]), int(world.agent[i, 0]), int(world.agent[i, 1]),
                                 -0.1 * i, -0.5, i == 2, i == 2, i, len(instr), min(i, len(instr)),
                                 instr[0].text, RUN, "fedcba9876543210")
        out.append(C.observation_msg(world.obs[i], info))
    return out


def _fields(msg, layout):
    return {name: getattr(msg, name) for name in layout.columns}


def test_each_layout_names_every_field_of_its_batch_and_element_message():
    for layout in BATCH_LAYOUTS.values():
        batch_type = getattr(M, layout.short_name)
        element_fields = set(getattr(M, layout.element_type.rsplit("/", 1)[-1]).get_fields_and_field_types())
        own = set(layout.columns) | set(layout.shared) | {layout.flat, layout.flat_lengths, "header"} - {None}
        assert own == set(batch_type.get_fields_and_field_types()), layout.short_name
        assert set(layout.columns) | set(layout.shared) | set(layout.constants) | ({layout.flat, "header"} - {None}) \
            == element_fields, layout.short_name


def test_observation_batch_round_trip_gives_each_observation_back():
    singles = [deserialize_message(serialize_message(o), M.Observation) for o in _observations()]  # float32s
    msg = OBSERVATION_BATCH.pack(M.ObservationBatch(), singles, run_id=RUN, world="original", channels=18,
                                 height=10, width=10)
    back = deserialize_message(serialize_message(msg), M.ObservationBatch)
    elements = OBSERVATION_BATCH.split(back)
    assert len(elements) == 3
    for single, e in zip(singles, elements):
        assert _fields(e, OBSERVATION_BATCH) == pytest.approx(_fields(single, OBSERVATION_BATCH))
        assert bytes(e.grid) == bytes(single.grid) and (e.run_id, e.world) == (RUN, "original")
        # the single protocol's checks take the element as they take the Observation
        if not e.done:
            assert np.array_equal(C.observation_from_msg(e), C.observation_from_msg(single))
        assert C.observation_info(e) == C.observation_info(single)


def test_answer_batches_round_trip_with_their_arrays_end_to_end():
    decisions = [P.SubtaskDecision(1, 4, pointer=0, pointer_distribution=(1.0, 0.0)),
                 P.SubtaskDecision(0, 2, pointer=2, pointer_distribution=(0.1, 0.2, 0.7), update=True, shift=1),
                 P.SubtaskDecision(2, 0)]
    cases = [
        (SUBTASK_BATCH, M.SubtaskArgumentsBatch, [C.subtask_msg(e, 3, d) for e, d in enumerate(decisions)],
         "pointer_distribution"),
        (ACTION_BATCH, M.ActionBatch, [C.action_msg(e, 1, e + 2, 0.5, np.full(13, 1 / 13)) for e in range(3)],
         "probabilities"),
        (ACTION_BATCH, M.ActionBatch, [C.action_msg(e, 1, e) for e in range(2)], "probabilities"),
        (TERMINATION_BATCH, M.TerminationBatch,
         [C.termination_msg(0, 0, None, None, 0.0, False), C.termination_msg(1, 5, 1, 3, 0.9, True)], None),
    ]
    for layout, batch_type, singles, flat in cases:
        back = deserialize_message(serialize_message(layout.pack(batch_type(), singles)), batch_type)
        elements = layout.split(back)
        assert len(elements) == len(singles)
        for single, e in zip(singles, elements):
            assert _fields(e, layout) == pytest.approx(_fields(single, layout)), layout.short_name
            if flat:
                assert np.allclose(getattr(e, flat), getattr(single, flat)) and \
                    len(getattr(e, flat)) == len(getattr(single, flat))
    assert C.subtask_from_msg(SUBTASK_BATCH.split(SUBTASK_BATCH.pack(M.SubtaskArgumentsBatch(), cases[0][2]))[1]) \
        == (0, 2)


def test_a_reader_s_numpy_arrays_split_as_rclpy_s():
    """rosbags decodes primitive arrays to NumPy: the same elements."""
    singles = [C.action_msg(e, 1, e, 0.5, np.full(13, 1 / 13)) for e in range(2)]
    msg = ACTION_BATCH.pack(M.ActionBatch(), singles)
    as_numpy = SimpleNamespace(header=msg.header, episode=np.array(msg.episode, np.uint32),
                               step=np.array(msg.step, np.uint32), action=np.array(msg.action, np.uint8),
                               action_name=list(msg.action_name), probability=np.array(msg.probability, np.float32),
                               probabilities=np.array(msg.probabilities, np.float32))
    for a, b in zip(ACTION_BATCH.split(as_numpy), ACTION_BATCH.split(msg), strict=True):
        assert _fields(a, ACTION_BATCH) == pytest.approx(_fields(b, ACTION_BATCH))
        assert np.array_equal(a.probabilities, b.probabilities)


def test_arrays_of_different_lengths_are_refused_whole():
    msg = ACTION_BATCH.pack(M.ActionBatch(), [C.action_msg(e, 1, e) for e in range(3)])
    msg.step = msg.step[:2]
    with pytest.raises(BatchShapeError, match="ActionBatch: step has 2 elements, episode has 3"):
        ACTION_BATCH.split(msg)
    msg = ACTION_BATCH.pack(M.ActionBatch(), [C.action_msg(e, 1, e) for e in range(3)])
    msg.probabilities = [0.5] * 4
    with pytest.raises(BatchShapeError, match="probabilities has 4 entries, not a multiple of the 3 elements"):
        ACTION_BATCH.split(msg)
    msg = SUBTASK_BATCH.pack(M.SubtaskArgumentsBatch(), [C.subtask_msg(0, 0, P.SubtaskDecision(0, 1))])
    msg.pointer_distribution_length = [3]
    with pytest.raises(BatchShapeError, match="pointer_distribution has 0 entries, pointer_distribution_length adds"):
        SUBTASK_BATCH.split(msg)
    msg = OBSERVATION_BATCH.pack(M.ObservationBatch(), _observations(2))
    msg.grid = bytes(len(msg.grid) + 1)
    with pytest.raises(BatchShapeError, match="grid has 3601 entries"):
        OBSERVATION_BATCH.split(msg)
    assert OBSERVATION_BATCH.split(M.ObservationBatch()) == []
    # a bag's own definition of another layout (the nested one of before: ActionBatch{actions: Action[]})
    with pytest.raises(BatchShapeError, match="ActionBatch: no episode array"):
        ACTION_BATCH.split(SimpleNamespace(header=None, actions=[C.action_msg(0, 0, 0)]))
