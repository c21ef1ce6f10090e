"""Subtasks, instructions and splits against the paper's Tables 6, 7 and 8; the instruction parser."""
from __future__ import annotations

import numpy as np
import pytest

from hcrl_ros.world.objects import OBJECT_ID, OBJECTS
from hcrl_ros.world.tasks import (
    ALL_INSTRUCTIONS, ALL_SUBTASKS, INSTRUCTION_OBJECTS, KIND_ID, MAX_INSTRUCTIONS, SEEN_INSTRUCTIONS,
    SEEN_SUBTASKS, SPLITS, UNSEEN_INSTRUCTIONS, UNSEEN_SUBTASKS, VALIDATION_INSTRUCTIONS, VALIDATION_SUBTASKS,
    Instruction, get_split, parse_instruction, parse_instruction_list, subtask_name,
)


def names(subtasks):
    return {subtask_name(v, o) for v, o in subtasks}


# ---------------------------------------------------------------- Table 6
def test_table6_counts():
    assert len(ALL_SUBTASKS) == 45 and len(set(ALL_SUBTASKS)) == 45
    assert len(SEEN_SUBTASKS) == 30
    assert len(VALIDATION_SUBTASKS) == 6
    assert len(set(VALIDATION_SUBTASKS) & set(SEEN_SUBTASKS)) == 3
    assert len(UNSEEN_SUBTASKS) == 15
    assert set(SEEN_SUBTASKS) | set(UNSEEN_SUBTASKS) == set(ALL_SUBTASKS)
    assert not set(SEEN_SUBTASKS) & set(UNSEEN_SUBTASKS)


def test_table6_entries():
    assert names(VALIDATION_SUBTASKS) == {"[visit, cow]", "[transform, pig]", "[pick_up, rock]",
                                          "[pick_up, candy]", "[transform, wood]", "[visit, box]"}
    assert "[transform, enemy]" in names(SEEN_SUBTASKS) and "[visit, enemy]" in names(SEEN_SUBTASKS)
    assert "[pick_up, enemy]" in names(UNSEEN_SUBTASKS)
    for name in ("cow", "enemy", "pig", "rock", "tree"):
        assert f"[pick_up, {name}]" in names(UNSEEN_SUBTASKS)
    for name in ("candy", "diamond", "milk", "pork", "wood"):
        assert f"[transform, {name}]" in names(UNSEEN_SUBTASKS)
    for name in ("box", "duck", "egg", "heart", "stone"):
        assert f"[visit, {name}]" in names(UNSEEN_SUBTASKS)


# ---------------------------------------------------------------- Table 7
def test_table7_counts():
    assert len(INSTRUCTION_OBJECTS) == 14 and "enemy" not in INSTRUCTION_OBJECTS
    assert len(ALL_INSTRUCTIONS) == 70 and len(set(ALL_INSTRUCTIONS)) == 70
    assert len(SEEN_INSTRUCTIONS) == 47
    assert len(UNSEEN_INSTRUCTIONS) == 23
    assert not set(SEEN_INSTRUCTIONS) & set(UNSEEN_INSTRUCTIONS)
    assert all(i.obj != OBJECT_ID["enemy"] for i in ALL_INSTRUCTIONS)


def test_table7_entries():
    seen = {i.text for i in SEEN_INSTRUCTIONS}
    for name in ("cow", "pig", "rock", "tree"):
        assert {f"Visit {name}", f"Transform {name}", f"Transform all {name}"} <= seen
        assert f"Pick up {name}" not in seen and f"Pick up all {name}" not in seen
    for name in ("candy", "diamond", "milk", "pork", "wood"):
        assert {f"Visit {name}", f"Pick up {name}", f"Pick up all {name}"} <= seen
        assert f"Transform {name}" not in seen and f"Transform all {name}" not in seen
    for name in ("box", "duck", "egg", "heart", "stone"):
        assert {f"Pick up {name}", f"Transform {name}", f"Pick up all {name}", f"Transform all {name}"} <= seen
        assert f"Visit {name}" not in seen
    assert {i.text for i in VALIDATION_INSTRUCTIONS} == {
        "Visit cow", "Transform pig", "Pick up rock", "Pick up all rock", "Pick up candy", "Pick up all diamond",
        "Transform all milk", "Transform wood", "Visit box", "Transform all duck"}


# ---------------------------------------------------------------- Table 8
@pytest.mark.parametrize("name,source,length,steps,has_all", [
    ("train", SEEN_INSTRUCTIONS, 4, 60, True),
    ("validation", VALIDATION_INSTRUCTIONS, 7, 90, True),
    ("test1", SEEN_INSTRUCTIONS, 20, 250, True),
    ("test2", UNSEEN_INSTRUCTIONS, 20, 250, True),
    ("test3", SEEN_INSTRUCTIONS, 20, 200, False),
    ("test4", UNSEEN_INSTRUCTIONS, 20, 200, False),
])
def test_table8_splits(name, source, length, steps, has_all):
    sp = get_split(name)
    assert sp.max_instructions == length and sp.max_steps == steps
    expect = set(source) if has_all else {i for i in source if not i.is_all}
    assert set(sp.instructions) == expect
    assert any(i.is_all for i in sp.instructions) == has_all
    lists = sp.sample_lists(np.random.default_rng(0), 50)
    assert lists.shape == (50, length, 2)
    assert {(int(k), int(o)) for k, o in lists.reshape(-1, 2)} <= {(i.kind, i.obj) for i in sp.instructions}


def test_split_sizes_and_errors():
    assert set(SPLITS) == {"train", "validation", "test1", "test2", "test3", "test4"}
    assert MAX_INSTRUCTIONS == 20
    assert len(get_split("test3").instructions) == 47 - 19  # 19 of the 28 `all` instructions are seen
    assert len(get_split("test4").instructions) == 23 - 9
    with pytest.raises(ValueError, match="unknown split 'test5'"):
        get_split("test5")
    with pytest.raises(ValueError, match="length 5"):
        get_split("train").sample_lists(np.random.default_rng(0), 3, length=5)
    with pytest.raises(ValueError, match="length 0"):
        get_split("train").sample_lists(np.random.default_rng(0), 3, length=0)


# ---------------------------------------------------------------- parsing
@pytest.mark.parametrize("ins", ALL_INSTRUCTIONS, ids=str)
def test_parse_round_trip(ins):
    assert parse_instruction(ins.text) == ins
    assert parse_instruction("  " + ins.text.upper().replace(" ", "   ") + " ") == ins


def test_parse_kinds():
    assert parse_instruction("Pick up all milk") == Instruction(KIND_ID["pick_up_all"], OBJECT_ID["milk"])
    assert parse_instruction("pick_up milk") == Instruction(KIND_ID["pick_up"], OBJECT_ID["milk"])
    assert parse_instruction("Transform all duck").is_all
    assert not parse_instruction("Transform duck").is_all
    assert parse_instruction("Transform all duck").subtask == (2, OBJECT_ID["duck"])
    assert str(parse_instruction("visit COW")) == "Visit cow"


def test_parse_list():
    texts = [i.text for i in ALL_INSTRUCTIONS[:20]]
    assert parse_instruction_list("; ".join(texts)) == list(ALL_INSTRUCTIONS[:20])
    assert parse_instruction_list("\n".join(texts) + "\n;\n") == list(ALL_INSTRUCTIONS[:20])
    with pytest.raises(ValueError, match="empty instruction list"):
        parse_instruction_list(" ; \n ")


@pytest.mark.parametrize("text,word", [
    ("Jump cow", "'jump'"),                 # unknown verb
    ("Visit unicorn", "'unicorn'"),          # unknown object
    ("Pick up all unicorns", "'unicorns'"),
    ("Transform all", "Transform all"),     # missing object: names the instruction word it expected it after
    ("Pick up", "Pick up"),
    ("Visit", "Visit"),
    ("Visit cow milk", "'cow milk'"),       # too many words
    ("", "empty"),
    ("   ", "empty"),
])
def test_parse_errors_name_the_offending_word(text, word):
    with pytest.raises(ValueError, match=word):
        parse_instruction(text)


def test_parse_error_lists_the_known_objects():
    with pytest.raises(ValueError) as err:
        parse_instruction("Visit unicorn")
    assert all(o in str(err.value) for o in OBJECTS)


def test_instruction_ids_are_checked():
    with pytest.raises(ValueError, match="kind id 5"):
        Instruction(5, 0)
    with pytest.raises(ValueError, match="object id 15"):
        Instruction(0, 15)
    with pytest.raises(ValueError, match="object id -1"):
        Instruction(0, -1)
