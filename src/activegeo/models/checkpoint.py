"""Checkpoints: a folder with safetensors weights, a JSON config and the vocabulary.

Layout of ``<dir>``::

    config.json        {"format": "activegeo-checkpoint", "format_version": 1, "kind": ...,
                        "config": builder kwargs, "weights_sha256": ..., "extra": {...}}
    model.safetensors  the state dict (no pickle anywhere)
    vocab.json         the word tokenizer, when there is one

Every file is written atomically; ``config.json`` last, so a folder with a config always
has the weights it names.  Loading refuses a missing or truncated file, another kind or
architecture, and wrong-shaped or wrong-dtype tensors, each with one UserError line that
names the file.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from activegeo.models.tokenizer import WordTokenizer
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_path, atomic_write_json, read_json, sha256_file

FORMAT, FORMAT_VERSION = "activegeo-checkpoint", 1
CONFIG, WEIGHTS, VOCAB = "config.json", "model.safetensors", "vocab.json"


def save_checkpoint(directory: str | Path, model: torch.nn.Module, kind: str, config: dict,
                    tokenizer: WordTokenizer | None = None, extra: dict | None = None) -> None:
    """Write ``model``'s weights, ``config`` (the builder kwargs) and the tokenizer to ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(directory / WEIGHTS) as tmp:
        save_file(state, str(tmp))
    if tokenizer is not None:
        tokenizer.save(directory / VOCAB)
    atomic_write_json(directory / CONFIG, {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, "config": config,
        "weights_sha256": sha256_file(directory / WEIGHTS), "has_vocab": tokenizer is not None,
        "extra": extra or {},
    })


def read_checkpoint(directory: str | Path, kind: str) -> tuple[dict, dict[str, torch.Tensor], WordTokenizer | None]:
    """-> (config.json contents, state dict on CPU, tokenizer or None); checks kind and integrity."""
    directory = Path(directory)
    meta = read_json(directory / CONFIG)
    cfg_path = directory / CONFIG
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise UserError("not an activegeo checkpoint config", cfg_path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise UserError(f"checkpoint format version {meta.get('format_version')} (expected {FORMAT_VERSION})", cfg_path)
    if meta.get("kind") != kind:
        raise UserError(f"checkpoint holds a {meta.get('kind')!r} model, expected {kind!r}", cfg_path)
    if not isinstance(meta.get("config"), dict):
        raise UserError("checkpoint config has no 'config' object", cfg_path)
    weights = directory / WEIGHTS
    if not weights.is_file():
        raise UserError("weights file is missing", weights)
    if sha256_file(weights) != meta.get("weights_sha256"):
        raise UserError("weights file is truncated or changed (checksum mismatch)", weights)
    try:
        state = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError) as exc:
        raise UserError(f"unreadable weights ({exc})", weights) from None
    tokenizer = WordTokenizer.load(directory / VOCAB) if meta.get("has_vocab") else None
    return meta, state, tokenizer


def load_state_strict(model: torch.nn.Module, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """Copy ``state`` into ``model``; any missing, unexpected, wrong-shaped or wrong-dtype
    tensor raises one UserError line naming ``path``."""
    own = model.state_dict()
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        names = (missing + unexpected)[:3]
        raise UserError(f"weights are of another architecture ({len(missing)} missing, "
                        f"{len(unexpected)} unexpected tensors, e.g. {', '.join(names)})", path)
    for name, t in state.items():
        if t.shape != own[name].shape or t.dtype != own[name].dtype:
            raise UserError(f"tensor {name} is {t.dtype} {tuple(t.shape)}, model expects "
                            f"{own[name].dtype} {tuple(own[name].shape)}", path)
    model.load_state_dict(state, strict=True)


LOCALIZER_KIND = "localizer"
# settings a loader may change without changing the architecture
_LOCALIZER_RUNTIME = {"reuse_init_for_mv", "freeze_pretrained"}


def save_localizer(directory: str | Path, loc, tokenizer: WordTokenizer | None = None,
                   extra: dict | None = None) -> None:
    """Save a :func:`~activegeo.models.registry.build_model` model (uses ``loc.config``)."""
    save_checkpoint(directory, loc, LOCALIZER_KIND, loc.config, tokenizer, extra)


def load_localizer(directory: str | Path, device="cpu", **overrides):
    """Rebuild and load a saved localizer -> (localizer, tokenizer or None, extra dict).

    ``overrides`` may only change runtime switches (``reuse_init_for_mv``, ``freeze_pretrained``).
    """
    from activegeo.models.registry import build_model

    bad = set(overrides) - _LOCALIZER_RUNTIME
    if bad:
        raise UserError(f"cannot override architecture settings {sorted(bad)} when loading", directory)
    meta, state, tokenizer = read_checkpoint(directory, LOCALIZER_KIND)
    try:
        loc = build_model(**{**meta["config"], **overrides})
    except TypeError as exc:
        raise UserError(f"checkpoint config does not describe a localizer ({exc})", Path(directory) / CONFIG) from None
    load_state_strict(loc, state, Path(directory) / WEIGHTS)
    return loc.to(device), tokenizer, meta.get("extra", {})
