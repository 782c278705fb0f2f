"""The process's decoded-image store: decode once, read-only, a changed file decoded anew,
the budget kept, errors unchanged."""

from __future__ import annotations

import os

import numpy as np
import pytest
from fake_dataset import SAT_PX, UAV_PX, write_dataset
from PIL import Image

from activegeo.data.dataset import GeoDataset
from activegeo.data.image_cache import DECODED, DecodedImages
from activegeo.utils.errors import UserError


def test_readers_share_one_decoded_read_only_array(tmp_path):
    images = write_dataset(tmp_path)
    first, second = GeoDataset(tmp_path, "test"), GeoDataset(tmp_path, "test")
    view = first.load_view("s00000", 3)
    np.testing.assert_array_equal(view, images[("s00000", 3)])
    assert second.load_view("s00000", 3) is view  # another reader of the same file: no decode
    assert first.load_satellite("s00001").shape == (SAT_PX, SAT_PX, 3)
    with pytest.raises(ValueError, match="read-only"):
        view[0, 0, 0] = 1


def test_a_rewritten_file_is_decoded_again(tmp_path):
    write_dataset(tmp_path)
    ds = GeoDataset(tmp_path, "test")
    old = ds.load_view("s00000", 1)
    path = ds.view_path("s00000", 1)
    new_pixels = np.full((UAV_PX, UAV_PX, 3), 7, np.uint8)
    Image.fromarray(new_pixels).save(path)
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a later write, even on a coarse clock
    np.testing.assert_array_equal(ds.load_view("s00000", 1), new_pixels)
    assert not np.array_equal(old, new_pixels)


def test_budget_counts_and_errors(tmp_path):
    write_dataset(tmp_path)
    ds = GeoDataset(tmp_path, "test")
    view_bytes = UAV_PX * UAV_PX * 3
    store = DecodedImages(budget_bytes=2 * view_bytes)
    paths = [ds.view_path("s00000", v) for v in (1, 3, 5)]
    for p in paths:
        store.load(p)
    assert store.used_bytes == 2 * view_bytes and store.misses == 3  # the third did not fit
    assert store.load(paths[0]) is store.load(paths[0]) and store.hits == 2
    assert store.load(paths[2]) is not store.load(paths[2])  # past the budget: decoded each time
    store.clear()
    assert (store.used_bytes, store.hits, store.misses) == (0, 0, 0)
    paths[1].write_bytes(b"not a png")
    for _ in range(2):  # a corrupt file is never cached: the same error on every read
        with pytest.raises(UserError, match="corrupt"):
            store.load(paths[1])
    paths[1].unlink()
    with pytest.raises(UserError, match="missing"):
        DECODED.load(paths[1])
