"""The decoded-pixel store: the build's entries are the decoded PNGs bit for bit, readers use
them instead of decoding, and a changed, corrupt or wrong-sized file behaves as without it."""

from __future__ import annotations

import numpy as np
import pytest
from fake_dataset import UAV_PX, write_dataset
from PIL import Image

from activegeo.data.dataset import GeoDataset
from activegeo.data.image_cache import DecodedImages
from activegeo.data.layout import decode_image
from activegeo.data.pixel_store import STORE_DIR, PixelStore
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json


def test_the_build_stores_every_image_as_its_png_decodes(tiny_dataset):
    store = PixelStore.of_dataset(tiny_dataset)
    assert store is not None
    checksums = read_json(tiny_dataset / "manifest.json")["checksums"]
    images = {rel: digest for rel, digest in checksums.items() if rel.endswith(".png")}
    assert len(images) == sum(1 for _ in (tiny_dataset / STORE_DIR).rglob("*.rgb"))
    for rel, digest in images.items():
        stored = store.get(digest)
        np.testing.assert_array_equal(stored, decode_image(tiny_dataset / rel))
        assert stored.dtype == np.uint8 and not stored.flags.writeable


def test_readers_take_the_stored_pixels_and_fill_the_store(tmp_path):
    images = write_dataset(tmp_path)
    GeoDataset(tmp_path, "test").load_view("s00000", 3)
    assert PixelStore.of_dataset(tmp_path) is None and not (tmp_path / STORE_DIR).exists()  # no folder: no store
    (tmp_path / STORE_DIR).mkdir()
    store, path = PixelStore.of_dataset(tmp_path), GeoDataset(tmp_path, "test").view_path("s00000", 3)
    first, second = DecodedImages(), DecodedImages()  # two processes' caches
    np.testing.assert_array_equal(first.load(path, (UAV_PX, UAV_PX), store), images[("s00000", 3)])
    assert (first.misses, first.from_disk) == (1, 0)  # decoded, then stored
    np.testing.assert_array_equal(second.load(path, (UAV_PX, UAV_PX), store), images[("s00000", 3)])
    assert (second.misses, second.from_disk) == (1, 1)  # the second reader did not decode
    with pytest.raises(UserError, match="expected 9x9"):  # a stored image still has its size checked
        DecodedImages().load(path, (9, 9), store)


def test_a_changed_corrupt_or_damaged_file_is_never_served_stale(tmp_path):
    write_dataset(tmp_path)
    (tmp_path / STORE_DIR).mkdir()
    store, path = PixelStore.of_dataset(tmp_path), GeoDataset(tmp_path, "test").view_path("s00000", 1)
    DecodedImages().load(path, None, store)
    new_pixels = np.full((UAV_PX, UAV_PX, 3), 7, np.uint8)
    Image.fromarray(new_pixels).save(path)  # other bytes: another entry
    np.testing.assert_array_equal(DecodedImages().load(path, None, store), new_pixels)
    entries = sorted((tmp_path / STORE_DIR).rglob("*.rgb"))
    assert len(entries) == 2
    for entry in entries:  # a truncated entry is ignored, decoded again and rewritten
        entry.write_bytes(entry.read_bytes()[:20])
    reader = DecodedImages()
    np.testing.assert_array_equal(reader.load(path, None, store), new_pixels)
    again = DecodedImages()
    again.load(path, None, store)
    assert reader.from_disk == 0 and again.from_disk == 1  # repaired for the next reader
    path.write_bytes(b"not a png")
    with pytest.raises(UserError, match="corrupt"):
        DecodedImages().load(path, None, store)
    path.unlink()
    with pytest.raises(UserError, match="missing"):
        DecodedImages().load(path, None, store)


def test_a_store_that_cannot_be_written_only_costs_decodes(tmp_path):
    images = write_dataset(tmp_path)
    (tmp_path / STORE_DIR).write_text("not a folder")  # every write under it fails
    store = PixelStore(tmp_path / STORE_DIR)
    path = GeoDataset(tmp_path, "test").view_path("s00000", 2)
    np.testing.assert_array_equal(DecodedImages().load(path, None, store), images[("s00000", 2)])
    assert not store.writable
