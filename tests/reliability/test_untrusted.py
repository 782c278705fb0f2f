"""Untrusted files: a pickle posing as weights or training state never runs; wrong tensors,
foreign checkpoints and paths escaping the dataset root are refused with one clear line."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from fake_dataset import read_lines, read_manifest, write_dataset, write_lines, write_manifest
from safetensors.torch import load_file, save_file

from activegeo.cli.main import main
from activegeo.data.dataset import GeoDataset
from activegeo.models.checkpoint import latest_checkpoint, load_localizer
from activegeo.policy.policy import ActionPolicy
from activegeo.train.common import publish_checkpoint
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json, sha256_file


class _Evil:
    """Unpickling this creates ``marker``: code from the file would have run."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("tb"))
    return latest_checkpoint(dst)[0]


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("activegeo: error: "), err
    return err[0]


@pytest.mark.parametrize("fix_checksum", [False, True])
def test_pickle_as_weights_is_refused_and_never_runs(rel_localizer, tiny_dataset, tmp_path, capsys, fix_checksum):
    ckpt = _copy_run(rel_localizer, tmp_path / "loc")
    marker = tmp_path / "pwned"
    weights = ckpt / "model.safetensors"
    weights.write_bytes(pickle.dumps(_Evil(marker)))
    if fix_checksum:  # an attacker who also rewrote config.json
        meta = json.loads((ckpt / "config.json").read_text())
        atomic_write_json(ckpt / "config.json", meta | {"weights_sha256": sha256_file(weights)})
    with pytest.raises(UserError, match="model.safetensors: (unreadable weights|weights file is truncated)"):
        load_localizer(ckpt)
    code = main(["eval", "--localizer", str(tmp_path / "loc"), "--data", str(tiny_dataset),
                 "--out", str(tmp_path / "ev"), "--max-episodes", "2"])
    assert code == 2 and "model.safetensors" in _one_error_line(capsys)
    assert not marker.exists()
    # the payload is live: unpickling it the unsafe way does run it
    pickle.loads(weights.read_bytes())
    assert marker.exists()


def test_pickle_as_training_state_is_refused_on_resume(rel_localizer, tiny_dataset, tmp_path, capsys):
    run = tmp_path / "loc"
    ckpt = _copy_run(rel_localizer, run)
    publish_checkpoint(run, int(ckpt.name.split("-")[1]), done=False)  # unfinished: --resume loads the state
    marker = tmp_path / "pwned"
    torch.save({"step": 1, "optimizer": _Evil(marker)}, ckpt / "train_state.pt")  # torch's own zip format
    saved = json.loads((run / "train_config.json").read_text())  # resume with the run's own settings
    flags = [f"--{k.replace('_', '-')}={saved[k]}" for k in ("steps", "batch_size", "lr", "warmup",
                                                             "checkpoint_every", "log_every")]
    flags += [x for k, v in saved["model"].items() for x in ("--model", f"{k}={json.dumps(v)}")]
    assert main(["train", "localizer", "--data", str(tiny_dataset), "--out", str(run), *flags,
                 "--resume", "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert "train_state.pt: training state holds objects other than tensors; refused" in line
    assert not marker.exists()
    torch.load(ckpt / "train_state.pt", weights_only=False)  # the unsafe way runs it
    assert marker.exists()


def _rewrite_weights(ckpt: Path, change) -> None:
    state = load_file(str(ckpt / "model.safetensors"))
    change(state)
    save_file(state, str(ckpt / "model.safetensors"))
    meta = json.loads((ckpt / "config.json").read_text())
    atomic_write_json(ckpt / "config.json", meta | {"weights_sha256": sha256_file(ckpt / "model.safetensors")})


def _first(state: dict, ndim: int) -> str:
    return next(k for k, v in state.items() if v.dtype == torch.float32 and v.ndim == ndim)


def _grow(s: dict) -> None:
    k = _first(s, 2)
    s[k] = torch.zeros(s[k].shape[0] + 1, s[k].shape[1])


def _to(dtype):
    def change(s: dict) -> None:
        k = _first(s, 1)
        s[k] = s[k].to(dtype)
    return change


@pytest.mark.parametrize("change, message", [
    (_grow, r"tensor .* is torch.float32 \(\d+, \d+\), model expects torch.float32"),
    (_to(torch.float64), r"tensor .* is torch.float64 .* model expects torch.float32"),
    (_to(torch.float16), r"tensor .* is torch.float16 .* model expects torch.float32"),
    (lambda s: s.pop(_first(s, 1)), r"weights are of another architecture \(1 missing, 0 unexpected"),
    (lambda s: s.update({"extra.weight": torch.zeros(3)}), r"weights are of another architecture \(0 missing, 1 unexpected"),
], ids=["shape", "float64", "float16", "missing", "unexpected"])
def test_wrong_tensors_give_one_clear_line(rel_localizer, rel_sft, tmp_path, change, message):
    ckpt = _copy_run(rel_localizer, tmp_path / "loc")
    _rewrite_weights(ckpt, change)
    with pytest.raises(UserError, match=r"model.safetensors: " + message):
        load_localizer(ckpt)
    shutil.copytree(rel_sft / "best", tmp_path / "pol")
    _rewrite_weights(tmp_path / "pol", change)
    with pytest.raises(UserError, match=r"model.safetensors: " + message):
        ActionPolicy.load(tmp_path / "pol")


def test_checkpoint_of_another_kind_or_config_is_refused(rel_localizer, rel_sft, tmp_path):
    with pytest.raises(UserError, match="holds a 'policy' model, expected 'localizer'"):
        load_localizer(rel_sft / "best")
    ckpt = _copy_run(rel_localizer, tmp_path / "loc")
    meta = json.loads((ckpt / "config.json").read_text())
    atomic_write_json(ckpt / "config.json", meta | {"config": {**meta["config"], "rm -rf": 1}})
    with pytest.raises(UserError, match="config.json: checkpoint config does not describe a localizer"):
        load_localizer(ckpt)
    (ckpt / "config.json").write_text("{not json")
    with pytest.raises(UserError, match="config.json: not valid JSON"):
        load_localizer(ckpt)


@pytest.mark.parametrize("scene", ["../../outside", "/etc", "s00000/../../x", "a/b", "..", "C:\\evil\\x"])
def test_annotation_scene_escaping_the_root_is_refused(tmp_path, scene):
    write_dataset(tmp_path, manifest=False)
    path = tmp_path / "test" / "annotations.jsonl"
    rows = read_lines(path)
    rows[1]["scene"] = scene
    write_lines(path, rows)
    with pytest.raises(UserError, match=r"annotations.jsonl:2: scene: (absolute path|path .* contains '\.\.'|name .* contains a path separator)"):
        GeoDataset(tmp_path, "test")


@pytest.mark.parametrize("where", ["scenes", "checksums"])
def test_manifest_paths_escaping_the_root_are_refused(tmp_path, where):
    write_dataset(tmp_path)
    m = read_manifest(tmp_path)
    if where == "scenes":
        m["splits"]["test"]["scenes"][0] = "../../etc"
    else:
        m["checksums"]["../secret"] = "0" * 64
    write_manifest(tmp_path, m)
    with pytest.raises(UserError, match=r"manifest.json: .*contains '\.\.'"):
        GeoDataset(tmp_path, "test")


@pytest.mark.parametrize("manifest", [True, False])
def test_scene_folder_symlinked_outside_the_root_is_refused(tmp_path, manifest):
    outside = tmp_path / "outside"
    write_dataset(outside)
    root = tmp_path / "ds"
    write_dataset(root, manifest=manifest)
    shutil.rmtree(root / "test" / "drone" / "s00001")
    (root / "test" / "drone" / "s00001").symlink_to(outside / "test" / "drone" / "s00001")
    with pytest.raises(UserError, match="s00001.* leaves the dataset root"):
        GeoDataset(root, "test")
