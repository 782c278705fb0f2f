"""Trainers: localizer (single-view base, multi-view adaptation), oracle, SFT, GRPO."""
