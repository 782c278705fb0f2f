"""Fuzzing the readers and the prompt entry points (hypothesis, bounded): annotation and
episode lines, the manifest, image files and prompt values either load, or raise one
UserError line; never another exception from deep inside."""

from __future__ import annotations

import copy
import io
import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from fake_dataset import SAT_PX, read_lines, write_dataset
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from activegeo.agent import Agent, LocalizationResult
from activegeo.data.dataset import GeoDataset
from activegeo.models.prompt_encoder import make_prompt_batch
from activegeo.models.tokenizer import WordTokenizer
from activegeo.utils.errors import UserError

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
DELETE = object()

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**70), 2**70),
                    st.sampled_from([-1.0, 0.0, 1e308, -1e308, 1e39, 0.5, 17]))
json_values = st.recursive(
    st.none() | st.booleans() | numbers | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=10)


def _perturbed(value, data):
    """``value`` with some numbers swapped for drawn ones (NaN, inf, huge, negative, ints)."""
    if isinstance(value, list):
        return [_perturbed(v, data) for v in value]
    if isinstance(value, int | float) and not isinstance(value, bool) and data.draw(st.booleans()):
        return data.draw(numbers)
    return value


def _mutate(row: dict, data, keys) -> dict:
    row = copy.deepcopy(row)
    for key in data.draw(st.lists(st.sampled_from(keys), unique=True, min_size=1, max_size=3)):
        how = data.draw(st.sampled_from(["delete", "random", "perturb"]))
        if how == "delete":
            row.pop(key, None)
        elif how == "random":
            row[key] = data.draw(json_values)
        else:
            row[key] = _perturbed(row.get(key), data)
    return row


def expect_clean(action):
    """Run ``action``; a UserError must be one line. Returns its result or the error."""
    try:
        return action()
    except UserError as exc:
        assert "\n" not in str(exc), str(exc)
        return exc


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    """One hand-written dataset with a manifest and one without (University-1652 style)."""
    roots = {}
    for name in ("manifest", "raw"):
        roots[name] = tmp_path_factory.mktemp("fuzz") / name
        write_dataset(roots[name], manifest=name == "manifest")
    return roots


class _Swap:
    """Replace a file's bytes for one example and put the original back afterwards."""

    def __init__(self, path: Path, data: bytes):
        self.path, self.data = path, data

    def __enter__(self):
        self.original = self.path.read_bytes()
        self.path.write_bytes(self.data)

    def __exit__(self, *exc):
        self.path.write_bytes(self.original)


def _lines(rows) -> bytes:
    return "".join(json.dumps(r) + "\n" for r in rows).encode()


@pytest.mark.parametrize("which", ["manifest", "raw"])
@FUZZ
@given(data=st.data())
def test_annotation_lines(datasets, which, data):
    path = datasets[which] / "test" / "annotations.jsonl"
    rows = read_lines(path)
    i = data.draw(st.integers(0, len(rows) - 1))
    rows[i] = _mutate(rows[i], data, sorted(rows[i]))
    with _Swap(path, _lines(rows)):
        expect_clean(lambda: GeoDataset(datasets[which], "test"))


@FUZZ
@given(data=st.data())
def test_episode_lines(datasets, data):
    path = datasets["manifest"] / "test" / "episodes.jsonl"
    rows = read_lines(path)
    i = data.draw(st.integers(0, len(rows) - 1))
    rows[i] = _mutate(rows[i], data, sorted(rows[i]))
    with _Swap(path, _lines(rows)):
        ds = expect_clean(lambda: GeoDataset(datasets["manifest"], "test"))
    if isinstance(ds, GeoDataset):  # accepted lines hold usable prompts
        for e in ds.episodes:
            assert e.point is None or all(math.isfinite(c) for c in e.point)
            assert e.box is None or np.isfinite(e.box).all()


@FUZZ
@given(line=st.one_of(st.text(max_size=40).map(str.encode), st.binary(max_size=40)),
       which=st.sampled_from(["annotations.jsonl", "episodes.jsonl"]))
def test_raw_jsonl_lines(datasets, line, which):
    path = datasets["manifest"] / "test" / which
    original = path.read_bytes()
    with _Swap(path, original + line.replace(b"\n", b" ") + b"\n"):
        expect_clean(lambda: GeoDataset(datasets["manifest"], "test"))


MANIFEST_KEYS = ["format", "format_version", "num_views", "viewpoints", "splits", "checksums",
                 "splits.test", "splits.test.scenes", "splits.test.image_px", "splits.test.unavailable_views",
                 "viewpoints.elevations_deg", "viewpoints.azimuths_per_ring", "viewpoints.distance_m"]


@FUZZ
@given(data=st.data())
def test_manifest(datasets, data):
    path = datasets["manifest"] / "manifest.json"
    m = json.loads(path.read_text())
    for dotted in data.draw(st.lists(st.sampled_from(MANIFEST_KEYS), unique=True, min_size=1, max_size=3)):
        *parents, key = dotted.split(".")
        node = m
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.update(_mutate({key: node.get(key)}, data, [key]))
    with _Swap(path, json.dumps(m).encode()):
        expect_clean(lambda: GeoDataset(datasets["manifest"], "test"))


def _png_with_size(w: int, h: int) -> bytes:
    """A PNG whose header claims ``w`` x ``h`` pixels (the data is one short row)."""
    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 7)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("which", ["manifest", "raw"])
@FUZZ
@given(data=st.data(), view=st.sampled_from([0, 1, 2, 54]))
def test_image_files(datasets, which, data, view):
    root = datasets[which]
    scene = "s00001"
    path = (root / "test" / "satellite" / scene / f"{scene}.png" if view == 0
            else root / "test" / "drone" / scene / f"image-{view:02d}.png")
    original = path.read_bytes()
    kind = data.draw(st.sampled_from(["random", "truncated", "header", "other-size"]))
    if kind == "random":
        blob = data.draw(st.binary(max_size=200))
    elif kind == "truncated":
        blob = original[: data.draw(st.integers(0, len(original) - 1))]
    elif kind == "header":
        blob = _png_with_size(data.draw(st.integers(1, 2**31 - 1)), data.draw(st.integers(1, 2**31 - 1)))
    else:
        buf = io.BytesIO()
        Image.new("RGB", (data.draw(st.integers(1, 40)), data.draw(st.integers(1, 40)))).save(buf, format="PNG")
        blob = buf.getvalue()
    with _Swap(path, blob):
        ds = expect_clean(lambda: GeoDataset(root, "test"))
        if isinstance(ds, GeoDataset):
            load = (lambda: ds.load_satellite(scene)) if view == 0 else (lambda: ds.load_view(scene, view))
            img = expect_clean(load)
            if isinstance(img, np.ndarray):  # accepted: a whole RGB image of the size the reader expects
                assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
                if view:
                    assert img.shape[1::-1] == ds.uav_size(scene)
                elif which == "manifest":  # without one, each satellite's own header is its size
                    assert img.shape[:2] == (SAT_PX, SAT_PX)


coords = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-1.0, 1e39, 1e308, 8.0]))
texts = st.one_of(st.none(), st.just(""), st.text(max_size=30), st.sampled_from(["the red tower", "zqx wvu"]))
prompts = st.fixed_dictionaries({}, optional={"point": st.lists(coords, min_size=2, max_size=2),
                                              "box": st.lists(coords, min_size=4, max_size=4), "text": texts})


@FUZZ
@given(items=st.lists(prompts, min_size=1, max_size=3),
       spec=st.sampled_from(["P", "B", "L", "P+B", "P+L", "B+L", "P+B+L"]))
def test_make_prompt_batch(items, spec):
    tok = WordTokenizer.build(["the red tower", "a blue house"])
    batch = expect_clean(lambda: make_prompt_batch(items, 16, tok, spec))
    if not isinstance(batch, UserError):
        assert np.isfinite(batch.point[batch.has_point].numpy()).all()
        assert np.isfinite(batch.box[batch.has_box].numpy()).all()
        assert (batch.has_point | batch.has_box | batch.has_text).all()


@pytest.fixture(scope="module")
def agent(rel_localizer, rel_sft, tiny_dataset):
    ds = GeoDataset(tiny_dataset, "test")
    return Agent.load(localizer=rel_localizer, policy=rel_sft), ds, ds.scenes[0]


@FUZZ
@given(prompt=prompts, initial_view=st.sampled_from([1, 7, 54]))
def test_agent_localize(agent, prompt, initial_view):
    agent, ds, scene = agent
    first = ds.load_view(scene, initial_view)
    res = expect_clean(lambda: agent.localize(ds.load_satellite(scene), first, prompt,
                                              acquire=lambda v: ds.load_view(scene, v), initial_view=initial_view,
                                              max_obs=3))
    if isinstance(res, LocalizationResult):
        assert len(res.box) == 4 and all(math.isfinite(c) for c in res.box)
        assert res.views[0] == initial_view and 1 <= len(res.views) <= 3
