"""Text prompts: object attributes plus a world-frame relation unique in the scene, and the
direction-word rewrite that goes with dihedral augmentation of the satellite image.

A prompt reads ``"the <adj> <colour> <shape> <north|east|south|west> of <anchor>"`` or
``"... nearest to <anchor>"``, where the anchor's own description is unique in the scene and
no other object matching the target's description satisfies the same relation.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from typing import Protocol

DIRECTIONS = ("north", "east", "south", "west")     # clockwise, 90 degrees apart
_DIR_ANGLE = {"north": 0.0, "east": 90.0, "south": 180.0, "west": 270.0}
RELATION_RADIUS_M = 40.0
_CLEAR_DEG = 35.0      # the target must lie this close to the named direction
_BLOCK_DEG = 55.0      # another look-alike this close to it makes the relation ambiguous
_NEAREST_MARGIN_M = 3.0


class _Obj(Protocol):
    index: int
    shape: str
    colour: str
    centre: tuple[float, float]
    height: float


def describe(obj: _Obj) -> str:
    """``"the tall white building"``: size adjective (buildings only), colour, shape."""
    if obj.shape == "tree":
        return "the tree"
    adj = ""
    if obj.shape == "building":
        adj = "low " if obj.height < 8.0 else "tall " if obj.height > 18.0 else ""
    return f"the {adj}{obj.colour} {obj.shape}"


def _bearing_deg(frm, to) -> float:
    """Compass bearing of ``to`` seen from ``frm`` (0 = north, clockwise)."""
    return math.degrees(math.atan2(to[0] - frm[0], to[1] - frm[1])) % 360.0


def _off_deg(bearing: float, direction: str) -> float:
    d = abs(bearing - _DIR_ANGLE[direction]) % 360.0
    return min(d, 360.0 - d)


def make_text(objects: list[_Obj], target: int) -> str | None:
    """A prompt for ``objects[target]`` that no other object satisfies, or None."""
    t = objects[target]
    desc = describe(t)
    same = [o for o in objects if o.index != t.index and describe(o) == desc]
    counts = Counter(describe(o) for o in objects)
    anchors = [o for o in objects
               if o.shape != "tree" and counts[describe(o)] == 1 and describe(o) != desc]
    dist = {o.index: math.dist(o.centre, t.centre) for o in anchors}
    anchors = sorted((o for o in anchors if dist[o.index] <= RELATION_RADIUS_M),
                     key=lambda o: (dist[o.index], o.index))
    for a in anchors:
        bearing = _bearing_deg(a.centre, t.centre)
        for direction in DIRECTIONS:
            if _off_deg(bearing, direction) > _CLEAR_DEG:
                continue
            clash = any(math.dist(o.centre, a.centre) <= RELATION_RADIUS_M + 5.0
                        and _off_deg(_bearing_deg(a.centre, o.centre), direction) < _BLOCK_DEG
                        for o in same)
            if not clash:
                return f"{desc} {direction} of {describe(a)}"
    for a in anchors:
        others = [math.dist(o.centre, a.centre) for o in same]
        if not others or min(others) > dist[a.index] + _NEAREST_MARGIN_M:
            return f"{desc} nearest to {describe(a)}"
    return None


_WORD = re.compile(r"north|east|south|west", re.IGNORECASE)
_COMPOUND = re.compile(r"\b(east|west)(-?)(north|south)\b", re.IGNORECASE)


def rotate_text(text: str, k_rot90: int, flip: bool) -> str:
    """Rewrite compass words for a satellite image rotated ``k_rot90`` x 90 degrees clockwise
    and then (if ``flip``) mirrored left-right, so the text still matches the image read
    with north up.

    After a clockwise quarter turn what lay north of an anchor lies to its right, i.e.
    "east" in the new image; a left-right mirror swaps east and west.  Compounds
    ("north-east", "southwest") are rewritten part by part and put back in north/south-first
    order.  Case of the first letter is kept.
    """
    k = k_rot90 % 4

    def swap(m: re.Match) -> str:
        word = m.group(0)
        new = DIRECTIONS[(DIRECTIONS.index(word.lower()) + k) % 4]
        if flip:
            new = {"east": "west", "west": "east"}.get(new, new)
        return new.capitalize() if word[0].isupper() else new

    out = _WORD.sub(swap, text)

    def reorder(m: re.Match) -> str:
        first, dash, second = m.group(1), m.group(2), m.group(3)
        if first[0].isupper():
            first, second = first.lower(), second.capitalize()
        return f"{second}{dash}{first}"

    return _COMPOUND.sub(reorder, out)

