"""Instruction segmentation on R2R- and RxR-style instructions (table-driven)."""

import pytest

from adageovln.memory.segmentation import split_instruction

CASES = [
    # R2R style: short, imperative, punctuation and "and"/"then" chains.
    (
        "Walk past the dining table and turn left into the hallway. Stop next to the bathroom door.",
        ["Walk past the dining table", "turn left into the hallway", "Stop next to the bathroom door"],
    ),
    (
        "Exit the bedroom, go down the stairs and then wait at the bottom next to the plant.",
        ["Exit the bedroom", "go down the stairs", "wait at the bottom next to the plant"],
    ),
    (
        "Go straight past the couch and chairs then take a right into the kitchen. Wait by the fridge.",
        ["Go straight past the couch and chairs", "take a right into the kitchen", "Wait by the fridge"],
    ),
    (
        "Turn around and walk into the next room. Once you are in the room, stop in front of the bed.",
        ["Turn around", "walk into the next room", "you are in the room", "stop in front of the bed"],
    ),
    (
        "walk up the stairs and turn right. walk down the hall and stop at the second door on the left",
        ["walk up the stairs", "turn right", "walk down the hall", "stop at the second door on the left"],
    ),
    ("Take the next left and stop.", ["Take the next left", "stop"]),
    ("Walk 2.5 meters forward and stop.", ["Walk 2.5 meters forward", "stop"]),
    (
        "Leave the office and head towards the kitchen and the dining area. Finally, wait near the island.",
        ["Leave the office", "head towards the kitchen and the dining area", "wait near the island"],
    ),
    # RxR style: long, descriptive, "you will see" statements, semicolons, "after that", "next".
    (
        "You are starting in a hallway facing a white door. Turn to your right and walk forward until you "
        "reach the end of the hall. Next, turn left and go through the open doorway; after that you will "
        "see a table with chairs next to it, stop there.",
        [
            "You are starting in a hallway facing a white door",
            "Turn to your right",
            "walk forward until you reach the end of the hall",
            "turn left",
            "go through the open doorway",
            "you will see a table with chairs next to it",
            "stop there",
        ],
    ),
    (
        "Now you are in a bedroom with a large bed on your left. Slowly turn around and exit the room "
        "through the door behind you. Afterwards move along the corridor, the paintings are on your right "
        "side, and stop just before the staircase.",
        [
            "you are in a bedroom with a large bed on your left",
            "Slowly turn around",
            "exit the room through the door behind you",
            "move along the corridor",
            "the paintings are on your right side",
            "stop just before the staircase",
        ],
    ),
    (
        "Go forward. Next to the sink, turn right\nand then continue to the laundry room",
        ["Go forward", "Next to the sink", "turn right", "continue to the laundry room"],
    ),
    ("Stand next to the window and look at the plant next to the sofa.", ["Stand next to the window", "look at the plant next to the sofa"]),
]


@pytest.mark.parametrize(("instruction", "expected"), CASES)
def test_split_instruction(instruction, expected):
    assert split_instruction(instruction) == expected


@pytest.mark.parametrize("blank", ["", "   ", "\n", ". , ;", "then, and then."])
def test_blank_or_marker_only_instructions_give_no_segments(blank):
    assert split_instruction(blank) == []


def test_segments_are_substrings_in_order():
    text = CASES[8][0]
    position = 0
    for segment in split_instruction(text):
        found = text.find(segment, position)
        assert found >= position
        position = found + len(segment)


def test_non_string_is_an_error():
    with pytest.raises(TypeError, match="str"):
        split_instruction(None)
