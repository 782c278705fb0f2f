"""Dataset presets (SPEC §4): split sizes, image sizes and the two generator configs."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from activegeo.synth.scene import GeneratorConfig
from activegeo.utils.errors import UserError

SPLITS = ("train", "val", "test", "zeroshot")

# the zero-shot (ActiveGeo-858 analogue) generator: other palette, denser layout, larger
# objects, sand ground, always 2 targets
SHIFTED = GeneratorConfig(
    palette=("pink", "cyan", "olive", "navy", "maroon", "lime", "beige", "silver"),
    ground="sand", objects=(24, 30), targets=(2, 2), member_gap_m=(1.5, 9.0),
    size_scale=1.15, occluder_height_m=(16.0, 36.0), occluder_gap_m=(0.3, 2.0),
    tree_share=0.15, min_gap_m=0.6,
)


@dataclass(frozen=True)
class DatasetPreset:
    """What ``build_dataset`` makes: scenes per split, image sides, generators."""

    name: str
    scenes: dict[str, int]
    uav_px: int
    sat_px: int
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    zeroshot_generator: GeneratorConfig = SHIFTED
    episodes_per_target: int = 4
    """train/val: random qualifying initial views per target."""
    min_initial_visibility: float = 0.15

    def generator_for(self, split: str) -> GeneratorConfig:
        return self.zeroshot_generator if split == "zeroshot" else self.generator


PRESETS: dict[str, DatasetPreset] = {
    p.name: p for p in [
        DatasetPreset("tiny", {"train": 4, "val": 2, "test": 2, "zeroshot": 2}, 40, 48),
        DatasetPreset("demo", {"train": 2000, "val": 100, "test": 100, "zeroshot": 400}, 64, 128),
        DatasetPreset("paper", {"train": 598, "val": 60, "test": 100, "zeroshot": 858}, 128, 128),
        DatasetPreset("large", {"train": 5000, "val": 100, "test": 100, "zeroshot": 858}, 128, 128),
    ]
}


def get_preset(name: str) -> DatasetPreset:
    """The preset called ``name`` (one of ``PRESETS``); unknown names raise UserError."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return PRESETS[name]


def custom_preset(base: str, **scenes: int) -> DatasetPreset:
    """``base`` with other split sizes, e.g. ``custom_preset("paper", train=40, test=40)``."""
    preset = get_preset(base)
    return replace(preset, name=f"{base}-custom", scenes={**preset.scenes, **scenes})
