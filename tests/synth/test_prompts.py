from activegeo.synth.prompts import describe, make_text, rotate_text
from activegeo.synth.scene import prism


def test_rotate_text_quarter_turns_and_flip():
    text = "the red tank north of the tall white building"
    assert rotate_text(text, 1, False) == "the red tank east of the tall white building"
    assert rotate_text(text, 2, False) == "the red tank south of the tall white building"
    assert rotate_text(text, 3, False) == "the red tank west of the tall white building"
    assert rotate_text(text, 4, False) == text
    assert rotate_text("west of it", 0, True) == "east of it"
    # rotate first, then mirror: north -> east -> west
    assert rotate_text("north of it", 1, True) == "west of it"
    assert rotate_text("North-east of it", 1, False) == "South-east of it"
    assert rotate_text("the southwest corner", 1, False) == "the northwest corner"
    assert rotate_text("the red tank nearest to the tower", 3, True) == "the red tank nearest to the tower"


def test_make_text_is_unique_among_lookalikes():
    objs = [
        prism(0, "tank", "red", (0, 10), (5, 5), 6),
        prism(1, "tank", "red", (0, -10), (5, 5), 6),
        prism(2, "building", "white", (0, 0), (8, 8), 25),
    ]
    assert describe(objs[2]) == "the tall white building"
    assert make_text(objs, 0) == "the red tank north of the tall white building"
    assert make_text(objs, 1) == "the red tank south of the tall white building"


def test_make_text_none_when_no_relation_separates_lookalikes():
    objs = [
        prism(0, "tank", "red", (0, 10), (5, 5), 6),
        prism(1, "tank", "red", (1, 10.5), (5, 5), 6),
        prism(2, "building", "white", (0, 0), (8, 8), 25),
    ]
    assert make_text(objs, 0) is None
