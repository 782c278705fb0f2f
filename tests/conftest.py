"""Shared fixtures."""

from __future__ import annotations

import json
import string
from pathlib import Path

import pytest
import torch

from activegeo.data.build import build_dataset


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """Root of the ``tiny`` SynthGeo preset (seed 0), built once per test session."""
    root = tmp_path_factory.mktemp("tiny_dataset") / "tiny"
    return build_dataset("tiny", root, workers=1, seed=0, progress=False)


@pytest.fixture(scope="session")
def tiny_dinov2(tmp_path_factory) -> Path:
    """A random tiny DINOv2 (hidden 32, 1 layer, patch 8) saved with ``save_pretrained``."""
    transformers = pytest.importorskip("transformers")
    path = tmp_path_factory.mktemp("dinov2")
    cfg = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                    intermediate_size=64, patch_size=8, image_size=32)
    torch.manual_seed(0)
    transformers.Dinov2Model(cfg).save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def tiny_clip(tmp_path_factory) -> Path:
    """A random tiny CLIP text model (hidden 32, 1 layer) and a letter tokenizer, saved."""
    transformers = pytest.importorskip("transformers")
    src, path = tmp_path_factory.mktemp("clip_src"), tmp_path_factory.mktemp("clip")
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    (src / "vocab.json").write_text(json.dumps(vocab))
    (src / "merges.txt").write_text("#version: 0.2\n")
    transformers.CLIPTokenizer(str(src / "vocab.json"), str(src / "merges.txt")).save_pretrained(path)
    cfg = transformers.CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64,
                                      num_hidden_layers=1, num_attention_heads=2,
                                      max_position_embeddings=32, bos_token_id=0, eos_token_id=1,
                                      pad_token_id=1)
    torch.manual_seed(0)
    transformers.CLIPTextModel(cfg).save_pretrained(path)
    return path
