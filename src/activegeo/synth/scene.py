"""Seed -> SynthGeo scene spec (SPEC §4).

World frame (as in :mod:`activegeo.geometry.viewpoints`): x east, y north, z up, metres,
origin at the scene centre.  Every object is a vertical convex prism (a yawed box, or a
regular polygon approximating a cylinder) standing on the ground; bounding circles plus a
gap keep footprints disjoint, which makes a per-object painter's order exact enough.

Layout, chosen so that the benchmark needs views and context (SPEC §4):

* look-alike **groups**: 4 objects of one shape class and colour and similar size inside a
  ~30 m cluster, sometimes a 5th member elsewhere; targets are drawn uniformly from group
  members, so neither appearance nor distance to the centre identifies them;
* **occluders**: tall buildings, towers and trees packed around every group member (not
  only the targets, so being surrounded is no cue either) at random angles, leaving some
  directions open;
* **fill** objects up to the scene's object count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from activegeo.synth.prompts import describe, make_text

# named colours (RGB); a generator config picks a palette of names from here
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (196, 48, 40), "blue": (46, 86, 190), "yellow": (222, 196, 54),
    "white": (232, 232, 226), "grey": (128, 128, 132), "orange": (226, 126, 36),
    "purple": (124, 62, 160), "brown": (120, 78, 44), "black": (40, 40, 44),
    "teal": (36, 140, 138),
    # shifted (zero-shot) palette
    "pink": (226, 120, 170), "cyan": (80, 200, 220), "olive": (120, 128, 40),
    "navy": (30, 40, 100), "maroon": (120, 30, 50), "lime": (150, 210, 60),
    "beige": (214, 198, 160), "silver": (180, 184, 192),
    # never a prompt colour: foliage of tree-like occluders
    "foliage": (46, 104, 44),
}
TARGET_SHAPES = ("building", "tank")
SIDES = {"building": 4, "tower": 8, "tank": 10, "tree": 6}


@dataclass(frozen=True)
class GeneratorConfig:
    """Knobs of the scene generator; the zero-shot split uses a shifted instance."""

    palette: tuple[str, ...] = ("red", "blue", "yellow", "white", "grey", "orange",
                                "purple", "brown", "black", "teal")
    ground: str = "grass"                         # "grass" | "sand" (texture family)
    extent_m: float = 120.0                       # satellite side, metres
    objects: tuple[int, int] = (22, 30)           # objects per scene, inclusive
    targets: tuple[int, int] = (2, 6)             # targets per scene, inclusive
    groups: tuple[int, int] = (2, 3)              # look-alike groups per scene
    member_gap_m: tuple[float, float] = (2.0, 12.0)  # between bounding circles of members
    group_span_m: float = 30.0                    # max centre distance inside a group
    far_members: tuple[float, ...] = (1.0, 0.3)   # chance of a 5th, 6th look-alike far away
    central_demotion: float = 0.4                 # see target selection
    central_radius_m: float = 26.0                # group centres inside this radius
    scene_radius_m: float = 48.0                  # every object inside this radius
    size_scale: float = 1.0                       # multiplies target/look-alike sizes
    occluders_per_member: tuple[int, int] = (3, 4)
    occluder_height_m: tuple[float, float] = (20.0, 36.0)
    occluder_gap_m: tuple[float, float] = (0.3, 2.5)
    tree_share: float = 0.25                      # share of occluders that are trees
    roads: tuple[int, int] = (1, 3)
    min_gap_m: float = 0.8                        # between bounding circles


@dataclass
class SceneObject:
    """One prism: ``footprint`` (n, 2) world xy, counter-clockwise; ``height`` metres."""

    index: int
    shape: str          # building | tower | tank | tree
    colour: str
    centre: tuple[float, float]
    footprint: np.ndarray
    height: float
    radius: float       # bounding circle of the footprint

    @property
    def description(self) -> str:
        return describe(self)


@dataclass
class Scene:
    """A scene spec: objects, targets (object indices) with their text, ground, sun."""

    seed: int
    config: GeneratorConfig
    objects: list[SceneObject]
    targets: list[int]
    texts: list[str]
    roads: list[tuple[float, float, float, float]]   # (x, y, angle rad, width m)
    sun: np.ndarray = field(default_factory=lambda: np.array([0.4, -0.5, 0.77]))

    def lookalikes(self, target_index: int) -> list[int]:
        """Indices of the other objects with the target's shape class and colour."""
        t = self.objects[target_index]
        return [o.index for o in self.objects
                if o.index != t.index and o.shape == t.shape and o.colour == t.colour]


def _footprint(shape: str, centre, size: tuple[float, float], yaw: float) -> np.ndarray:
    n = SIDES[shape]
    if shape == "building":
        sx, sy = size
        local = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2
    else:
        ang = np.arange(n) * 2 * math.pi / n
        local = size[0] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    c, s = math.cos(yaw), math.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(centre)


def prism(index: int, shape: str, colour: str, centre, size: tuple[float, float],
          height: float, yaw: float = 0.0) -> SceneObject:
    """A scene object: ``size`` = (side x, side y) for buildings, (radius, radius) otherwise."""
    radius = math.hypot(*size) / 2 if shape == "building" else size[0]
    return SceneObject(index, shape, colour, (float(centre[0]), float(centre[1])),
                       _footprint(shape, centre, size, yaw), float(height), float(radius))


class _Layout:
    """Objects placed so far, with rejection sampling against their bounding circles."""

    def __init__(self, cfg: GeneratorConfig, rng: np.random.Generator):
        self.cfg, self.rng, self.objects = cfg, rng, []

    def fits(self, centre, radius: float) -> bool:
        if math.hypot(*centre) + radius > self.cfg.scene_radius_m:
            return False
        return all(math.hypot(centre[0] - o.centre[0], centre[1] - o.centre[1])
                   >= radius + o.radius + self.cfg.min_gap_m for o in self.objects)

    def add(self, shape, colour, centre, size, height) -> SceneObject | None:
        obj = prism(len(self.objects), shape, colour, centre, size, height,
                    float(self.rng.uniform(0, math.pi)))
        if not self.fits(centre, obj.radius):
            return None
        self.objects.append(obj)
        return obj


def _member_size(shape: str, base: tuple[float, float, float], rng) -> tuple[tuple, float]:
    j = rng.uniform(0.9, 1.1, size=3)
    if shape == "building":
        return (base[0] * j[0], base[1] * j[1]), base[2] * j[2]
    return (base[0] * j[0], base[0] * j[0]), base[2] * j[2]


def _occluder(rng, cfg: GeneratorConfig, colours: list[str]):
    """(shape, colour, size, height) of a random occluder."""
    lo, hi = cfg.occluder_height_m
    if rng.random() < cfg.tree_share:
        r = rng.uniform(2.5, 4.0)
        return "tree", "foliage", (r, r), rng.uniform(8.0, 14.0)
    if rng.random() < 0.3:
        r = rng.uniform(3.0, 4.5)
        return "tower", str(rng.choice(colours)), (r, r), rng.uniform(lo, hi)
    return ("building", str(rng.choice(colours)),
            (rng.uniform(7, 13), rng.uniform(7, 13)), rng.uniform(lo, hi))


def _try_generate(seed: int, cfg: GeneratorConfig, rng: np.random.Generator) -> Scene | None:
    lay = _Layout(cfg, rng)
    n_groups = int(rng.integers(cfg.groups[0], cfg.groups[1] + 1))
    combos = [(s, c) for s in TARGET_SHAPES for c in cfg.palette]
    picks = rng.choice(len(combos), size=n_groups, replace=False)
    groups: list[list[SceneObject]] = []
    clusters: list[list[SceneObject]] = []
    for gi in picks:
        shape, colour = combos[gi]
        sc = cfg.size_scale
        if shape == "building":
            base = (rng.uniform(10, 15) * sc, rng.uniform(10, 15) * sc, rng.uniform(3.5, 8) * sc)
        else:
            r = rng.uniform(5.0, 7.0) * sc
            base = (r, r, rng.uniform(3.5, 7) * sc)
        members: list[SceneObject] = []
        for _ in range(200):
            if len(members) == 4:
                break
            size, h = _member_size(shape, base, rng)
            pos = rng.normal(size=2) * cfg.central_radius_m / 2
            if math.hypot(*pos) > cfg.central_radius_m:
                continue
            if members:  # beside a random earlier member, leaving room for occluders
                near = members[int(rng.integers(len(members)))]
                r = math.hypot(*size) / 2 if shape == "building" else size[0]
                ang = rng.uniform(0, 2 * math.pi)
                d = near.radius + r + rng.uniform(*cfg.member_gap_m)
                pos = np.asarray(near.centre) + d * np.array([math.cos(ang), math.sin(ang)])
                if max(math.dist(pos, m.centre) for m in members) > cfg.group_span_m:
                    continue
            if (obj := lay.add(shape, colour, pos, size, h)) is not None:
                members.append(obj)
        if len(members) < 3:
            return None
        clusters.append(list(members))  # targets come from here, never the far members
        for prob in cfg.far_members:
            if rng.random() >= prob:
                break
            for _ in range(100):
                pos = rng.uniform(-1, 1, size=2) * cfg.scene_radius_m
                if min(math.hypot(*(pos - m.centre)) for m in members) < cfg.group_span_m:
                    continue
                size, h = _member_size(shape, base, rng)
                if (obj := lay.add(shape, colour, pos, size, h)) is not None:
                    members.append(obj)
                    break
        groups.append(members)

    # occluder colours never repeat a group's (shape, colour): no accidental look-alikes
    group_colours = {m.colour for g in groups for m in g}
    occ_colours = [c for c in cfg.palette if c not in group_colours]
    n_obj = int(rng.integers(cfg.objects[0], cfg.objects[1] + 1))
    members = [m for g in groups for m in g]
    rng.shuffle(members)
    for m in members:
        k = int(rng.integers(cfg.occluders_per_member[0], cfg.occluders_per_member[1] + 1))
        for _ in range(k):
            if len(lay.objects) >= n_obj:
                break
            for _ in range(20):
                shape, colour, size, h = _occluder(rng, cfg, occ_colours)
                r = math.hypot(*size) / 2 if shape == "building" else size[0]
                ang = rng.uniform(0, 2 * math.pi)
                d = m.radius + r + rng.uniform(*cfg.occluder_gap_m) + cfg.min_gap_m
                pos = np.asarray(m.centre) + d * np.array([math.cos(ang), math.sin(ang)])
                if lay.add(shape, colour, pos, size, h) is not None:
                    break
    for _ in range(400):
        if len(lay.objects) >= n_obj:
            break
        shape, colour, size, h = _occluder(rng, cfg, occ_colours)
        if rng.random() < 0.5 and shape == "building":
            h = rng.uniform(4.0, cfg.occluder_height_m[1])
        lay.add(shape, colour, rng.uniform(-1, 1, size=2) * cfg.scene_radius_m, size, h)
    if len(lay.objects) < cfg.objects[0]:
        return None

    # targets: uniform over group members with a unique text, at least one per group
    n_targets = int(rng.integers(cfg.targets[0], cfg.targets[1] + 1))
    texts: dict[int, str] = {}
    # the member nearest the scene centre goes to the back of its queue 40% of the time:
    # selection for a unique text otherwise favours it, and position must not give it away
    order = []
    for g in clusters:
        queue = [int(i) for i in rng.permutation([m.index for m in g])]
        central = min(g, key=lambda m: math.hypot(*m.centre)).index
        if rng.random() < cfg.central_demotion:
            queue.remove(central)
            queue.append(central)
        order.append(queue)
    while len(texts) < n_targets and any(order):
        for cand in order:
            if len(texts) >= n_targets or not cand:
                continue
            idx = int(cand.pop(0))
            text = make_text(lay.objects, idx)
            if text is not None:
                texts[idx] = text
    if len(texts) < max(2, min(n_targets, cfg.targets[0])):
        return None
    targets = sorted(texts)
    roads = []
    for _ in range(int(rng.integers(cfg.roads[0], cfg.roads[1] + 1))):
        roads.append((float(rng.uniform(-30, 30)), float(rng.uniform(-30, 30)),
                      float(rng.uniform(0, math.pi)), float(rng.uniform(5, 9))))
    az, el = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(35, 65))
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    return Scene(seed, cfg, lay.objects, targets, [texts[t] for t in targets], roads, sun)


def generate_scene(seed: int, cfg: GeneratorConfig | None = None) -> Scene:
    """Deterministic scene for ``seed`` (retries internally with derived sub-streams)."""
    cfg = cfg or GeneratorConfig()
    for attempt in range(100):
        rng = np.random.default_rng([seed, attempt])
        scene = _try_generate(seed, cfg, rng)
        if scene is not None:
            return scene
    raise RuntimeError(f"no valid scene for seed {seed} after 100 attempts")
