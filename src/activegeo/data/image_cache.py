"""Decoded images shared by every dataset reader of one process (ours).

A training stage reads the same images many times (the base's 3,500 steps of 32 samples
come back to the same ~110k drone views and 2k satellites; stage 1's trajectories and the
encoder's pairs too); decoding a 64-px PNG takes 0.2-0.6 ms.  The demo's processes (each
training run has its own, ``pipeline.run_in_fresh_process``) read 192k images that are not yet
in their memory and read one from memory 246k times (its ``summary.json`` counts them); across
processes, a dataset's :class:`~activegeo.data.pixel_store.PixelStore` holds the pixels, so
that none of those 192k reads has to decode.
:data:`DECODED` keeps each decoded image once per process, keyed by the file's path, size and
inode, modification and change times (a file rewritten or replaced is decoded again; only an
in-place rewrite to the same size within one tick of the file system's clock would go unseen)
and the size the reader expects.

Cached arrays are read-only (``np.uint8 (H, W, 3)``): every reader gets the same array, so
a caller that wants to change pixels must copy first; an in-place write raises instead of
silently corrupting every later read.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from activegeo.data.layout import decode_image
from activegeo.data.pixel_store import PixelStore

DEFAULT_BUDGET_BYTES = 3 << 30
"""3 GiB: the demo's ~122k decoded images (every split) take ~1.5 GB."""


class DecodedImages:
    """A decode-once store of images up to ``budget_bytes``; past the budget images are
    decoded on every read (nothing is evicted: a training stage reads its images uniformly,
    so no recency rule would keep the right ones)."""

    def __init__(self, budget_bytes: int = DEFAULT_BUDGET_BYTES):
        self.budget_bytes = budget_bytes
        self.used_bytes = 0
        self.hits = 0
        self.misses = 0
        self.from_disk = 0
        """Of the misses, those read from a pixel store instead of decoded."""
        self._images: dict[tuple, np.ndarray] = {}

    def load(self, path: Path, expected_wh: tuple[int, int] | None = None,
             pixels: PixelStore | None = None) -> np.ndarray:
        """:func:`~activegeo.data.layout.decode_image` of ``path``, decoded at most once while
        the file is unchanged (and, given the dataset's ``pixels`` store, at most once over all
        processes); a missing or corrupt file raises its UserError every time."""
        try:
            st = os.stat(path)
        except OSError:  # missing: decode_image says so in its own words
            return decode_image(path, expected_wh)
        key = (os.fspath(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns, expected_wh)
        image = self._images.get(key)
        if image is not None:
            self.hits += 1
            return image
        self.misses += 1
        if pixels is None:
            image = decode_image(path, expected_wh)
        else:
            image, decoded = pixels.load(path, expected_wh)
            self.from_disk += not decoded
        image.flags.writeable = False
        if self.used_bytes + image.nbytes <= self.budget_bytes:
            self._images[key] = image
            self.used_bytes += image.nbytes
        return image

    def clear(self) -> None:
        """Drop every image (and the counts)."""
        self._images.clear()
        self.used_bytes = self.hits = self.misses = self.from_disk = 0


DECODED = DecodedImages()
"""The process's store, read by :meth:`GeoDataset.load_view <activegeo.data.dataset.GeoDataset.load_view>`
and :meth:`~activegeo.data.dataset.GeoDataset.load_satellite`."""
