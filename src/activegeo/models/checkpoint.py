"""Checkpoints: a folder with safetensors weights, a JSON config and the vocabulary.

Layout of ``<dir>``::

    config.json        {"format": "activegeo-checkpoint", "format_version": 1, "kind": ...,
                        "config": builder kwargs, "weights_sha256": ..., "extra": {...},
                        "references": {module path: {"source": folder, "sha256": ...}}}
    model.safetensors  the state dict (no pickle anywhere), less the referenced modules
    vocab.json         the word tokenizer, when there is one

A frozen pretrained backbone (DINOv2, CLIP text) is not stored: ``references`` names the
local folder it loads from and the sha256 of its weights (:func:`weights_sha256`), so a
ViT-L run's checkpoints stay small.  Loading rebuilds it from that folder and refuses other
weights there (one UserError line).

Every file is written atomically; ``config.json`` last, so a folder with a config always
has the weights it names.  Loading refuses a missing or truncated file, another kind or
architecture, and wrong-shaped or wrong-dtype tensors, each with one UserError line that
names the file.

A training *run* folder holds such checkpoints behind a pointer::

    <run>/latest.json        {"step", "dir", "done"}: the newest complete checkpoint
    <run>/ckpt-XXXXXXX/      one checkpoint (weights + training state)
    <run>/train_config.json  the run's resolved settings

:func:`load_trained_localizer` opens the checkpoint a run serves; trainers write the layout
(``activegeo.train.common.publish_checkpoint``).
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from activegeo.models.localizer import weights_sha256
from activegeo.models.tokenizer import HFTokenizer, WordTokenizer
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_path, atomic_write_json, read_json, sha256_file

FORMAT, FORMAT_VERSION = "activegeo-checkpoint", 1
CONFIG, WEIGHTS, VOCAB = "config.json", "model.safetensors", "vocab.json"
LATEST_FILE, CONFIG_FILE = "latest.json", "train_config.json"


def save_checkpoint(directory: str | Path, model: torch.nn.Module, kind: str, config: dict,
                    tokenizer: WordTokenizer | None = None, extra: dict | None = None,
                    references: dict[str, dict] | None = None) -> None:
    """Write ``model``'s weights, ``config`` (the builder kwargs) and the tokenizer to
    ``directory``; the submodules named in ``references`` are left out of the weights."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    references = references or {}
    prefixes = tuple(f"{name}." for name in references)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()
             if not (prefixes and k.startswith(prefixes))}
    with atomic_path(directory / WEIGHTS) as tmp:
        save_file(state, str(tmp))
    if tokenizer is not None:
        tokenizer.save(directory / VOCAB)
    atomic_write_json(directory / CONFIG, {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, "config": config,
        "weights_sha256": sha256_file(directory / WEIGHTS), "has_vocab": tokenizer is not None,
        "extra": extra or {}, "references": references,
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


def pretrained_references(loc) -> dict[str, dict]:
    """The frozen pretrained backbones of ``loc``: module path -> {"source": its folder,
    "sha256": :func:`weights_sha256` of its weights} (one hash per shared instance)."""
    hashes: dict[int, str] = {}
    refs = {}
    for name, enc in loc.pretrained_backbones().items():
        if enc.frozen:
            if id(enc.model) not in hashes:
                hashes[id(enc.model)] = weights_sha256(enc.model.state_dict())
            refs[f"{name}.model"] = {"source": enc.source, "sha256": hashes[id(enc.model)]}
    return refs


def _with_references(loc, meta: dict, state: dict[str, torch.Tensor], cfg_path: Path) -> dict[str, torch.Tensor]:
    """``state`` plus the referenced backbones' weights as rebuilt from their folders, after
    checking each folder still holds the weights the checkpoint names."""
    refs = meta.get("references") or {}
    if not isinstance(refs, dict):
        raise UserError("checkpoint 'references' is not an object", cfg_path)
    state = dict(state)
    for name, ref in refs.items():
        try:
            module = loc.get_submodule(name)
        except AttributeError:
            raise UserError(f"checkpoint references a backbone '{name}' this model does not have", cfg_path) from None
        own = module.state_dict()
        if not isinstance(ref, dict) or weights_sha256(own) != ref.get("sha256"):
            source = ref.get("source") if isinstance(ref, dict) else None
            raise UserError(f"pretrained weights differ from the ones checkpoint {cfg_path.parent} was trained "
                            f"with (sha256 of '{name}' does not match)", source)
        state.update({f"{name}.{k}": v for k, v in own.items()})
    return state


def save_localizer(directory: str | Path, loc, tokenizer: WordTokenizer | HFTokenizer | None = None,
                   extra: dict | None = None) -> None:
    """Save a :func:`~activegeo.models.registry.build_model` model (uses ``loc.config``);
    frozen pretrained backbones are referenced, not stored (:func:`pretrained_references`)."""
    words = tokenizer if isinstance(tokenizer, WordTokenizer) else None  # CLIP's loads from clip_path
    save_checkpoint(directory, loc, LOCALIZER_KIND, loc.config, words, extra, pretrained_references(loc))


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
    except (TypeError, ValueError) as exc:
        raise UserError(f"checkpoint config does not describe a localizer ({exc})", Path(directory) / CONFIG) from None
    state = _with_references(loc, meta, state, Path(directory) / CONFIG)
    load_state_strict(loc, state, Path(directory) / WEIGHTS)
    if tokenizer is None and loc.config.get("text_backbone") == "clip":
        tokenizer = HFTokenizer(loc.config["clip_path"])
    return loc.to(device), tokenizer, meta.get("extra", {})


# --- run folders ---------------------------------------------------------------------------
def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / f"ckpt-{step:07d}"


def latest_checkpoint(run_dir: str | Path) -> tuple[Path, dict] | None:
    """(folder, pointer) of the newest published checkpoint of a run, or None."""
    pointer = Path(run_dir) / LATEST_FILE
    if not pointer.is_file():
        return None
    info = read_json(pointer)
    folder = Path(run_dir) / str(info.get("dir", ""))
    if not folder.is_dir() or folder.parent != Path(run_dir):
        raise UserError(f"points at a missing checkpoint folder {info.get('dir')!r}", pointer)
    return folder, info


def model_dir(run_dir: str | Path) -> Path:
    """The weights folder of a finished (or the newest) checkpoint of a run."""
    found = latest_checkpoint(run_dir)
    if found is None:
        raise UserError("not a training run (no latest.json)", run_dir)
    return found[0]


def read_run_config(run_dir: str | Path) -> dict:
    """A run's ``train_config.json`` ({} when it has none, e.g. a hand-made folder)."""
    path = Path(run_dir) / CONFIG_FILE
    return read_json(path) if path.is_file() else {}


def load_trained_localizer(run: str | Path, device="cpu", **overrides):
    """(localizer in eval mode, tokenizer, train config dict) of a finished or newest run."""
    loc, tok, _ = load_localizer(model_dir(run), device=device, **overrides)
    loc.eval()
    return loc, tok, read_run_config(run)
