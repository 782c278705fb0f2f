import math

import numpy as np

from activegeo.synth.presets import SHIFTED
from activegeo.synth.scene import COLOURS, GeneratorConfig, generate_scene


def test_same_seed_same_scene():
    a, b = generate_scene(11), generate_scene(11)
    assert a.texts == b.texts and a.targets == b.targets
    for oa, ob in zip(a.objects, b.objects, strict=True):
        np.testing.assert_array_equal(oa.footprint, ob.footprint)
    assert generate_scene(12).texts != a.texts


def test_scene_rules():
    cfg = GeneratorConfig()
    for seed in range(6):
        s = generate_scene(seed, cfg)
        assert cfg.objects[0] <= len(s.objects) <= cfg.objects[1]
        assert cfg.targets[0] <= len(s.targets) <= cfg.targets[1]
        assert len(set(s.texts)) == len(s.texts)
        for i, o in enumerate(s.objects):
            assert o.colour in COLOURS
            for p in s.objects[i + 1:]:  # bounding circles never touch: footprints disjoint
                assert math.dist(o.centre, p.centre) >= o.radius + p.radius
        for t in s.targets:
            near = [i for i in s.lookalikes(t)
                    if math.dist(s.objects[i].centre, s.objects[t].centre) <= cfg.group_span_m]
            assert len(near) >= 2
            assert s.objects[t].shape in ("building", "tank")


def test_shifted_generator_uses_its_palette_and_two_targets():
    s = generate_scene(3, SHIFTED)
    assert len(s.targets) == 2
    assert {s.objects[t].colour for t in s.targets} <= set(SHIFTED.palette)
