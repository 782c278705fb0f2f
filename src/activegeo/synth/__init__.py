"""SynthGeo: procedural scenes, renderer, text prompts and dataset presets (SPEC §4)."""
