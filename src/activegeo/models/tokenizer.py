"""Text tokenizers for the prompt encoder.

:class:`WordTokenizer` is the default: a word-level vocabulary built from the training
texts, ``<pad>`` = 0, ``<unk>`` = 1, saved with the checkpoint as JSON.
:class:`HFTokenizer` wraps a ``transformers`` tokenizer from a local directory (the CLIP
text option).  Both expose ``encode_batch(texts, max_len) -> (ids (B, L) long, pad (B, L)
bool True = padding)``; an empty text gives an all-padding row.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import torch

from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json, read_json

PAD, UNK = "<pad>", "<unk>"
_WORD = re.compile(r"[a-z0-9]+")


def split_words(text: str) -> list[str]:
    """Lower-case alphanumeric words of ``text`` (punctuation dropped)."""
    return _WORD.findall(text.lower())


def _pad_rows(rows: list[list[int]], max_len: int, pad_id: int):
    length = max([min(len(r), max_len) for r in rows] + [0])
    ids = torch.full((len(rows), length), pad_id, dtype=torch.long)
    pad = torch.ones((len(rows), length), dtype=torch.bool)
    for i, row in enumerate(rows):
        row = row[:max_len]
        ids[i, : len(row)] = torch.tensor(row, dtype=torch.long)
        pad[i, : len(row)] = False
    return ids, pad


class WordTokenizer:
    """Word-level tokenizer; unknown words map to ``<unk>``."""

    kind = "words"

    def __init__(self, vocab: list[str]):
        if vocab[:2] != [PAD, UNK] or len(set(vocab)) != len(vocab):
            raise ValueError("vocab must start with <pad>, <unk> and have no duplicates")
        self.vocab = list(vocab)
        self.index = {w: i for i, w in enumerate(self.vocab)}

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 1) -> WordTokenizer:
        """Vocabulary of every word seen ``min_count`` times, most frequent first (ties by word)."""
        counts = Counter(w for t in texts for w in split_words(t or ""))
        words = sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w))
        return cls([PAD, UNK, *words])

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    @property
    def pad_id(self) -> int:
        return 0

    def encode(self, text: str) -> list[int]:
        return [self.index.get(w, 1) for w in split_words(text or "")]

    def encode_batch(self, texts: list[str | None], max_len: int):
        """Texts -> (ids (B, L) long, pad (B, L) bool), L = longest row, at most ``max_len``."""
        return _pad_rows([self.encode(t or "") for t in texts], max_len, self.pad_id)

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, {"format": "activegeo-vocab", "format_version": 1, "vocab": self.vocab})

    @classmethod
    def load(cls, path: str | Path) -> WordTokenizer:
        obj = read_json(path)
        if not isinstance(obj, dict) or obj.get("format") != "activegeo-vocab":
            raise UserError("not an activegeo vocabulary file", path)
        vocab = obj.get("vocab")
        if not isinstance(vocab, list) or not all(isinstance(w, str) for w in vocab):
            raise UserError("vocabulary is not a list of words", path)
        try:
            return cls(vocab)
        except ValueError as exc:
            raise UserError(str(exc), path) from None


class HFTokenizer:
    """A ``transformers`` tokenizer loaded from a local directory (no download)."""

    kind = "hf"

    def __init__(self, path: str | Path):
        from transformers import AutoTokenizer

        self.path = str(path)
        try:
            self.tok = AutoTokenizer.from_pretrained(self.path, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise UserError(f"cannot load a tokenizer ({exc.__class__.__name__})", path) from None
        self.pad_id = self.tok.pad_token_id if self.tok.pad_token_id is not None else 0

    @property
    def vocab_size(self) -> int:
        return len(self.tok)

    def encode_batch(self, texts: list[str | None], max_len: int):
        rows = [self.tok(t, truncation=True, max_length=max_len)["input_ids"] if t else [] for t in texts]
        return _pad_rows(rows, max_len, self.pad_id)
