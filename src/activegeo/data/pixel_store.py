"""Decoded images kept on disk beside a dataset, shared by every process (ours).

The demo trains each stage in a fresh process (``pipeline.run_in_fresh_process``), and each
process decoded the same PNGs again: 192k decodes at ~0.4 ms over a demo.  A dataset with a
``.pixels`` folder keeps the pixels of every image read from it there, named by the sha256 of
the image file's bytes: a reader hashes the file (~0.02 ms for a 9 KB PNG) and reads its
stored pixels (~0.02 ms) instead of decoding it.  Naming by content makes a stale entry
impossible: a file rewritten with other bytes has another name, and a corrupt or truncated
file matches nothing, so it is decoded and fails with its own error as before.

``build_dataset`` makes the folder and fills it as it renders; another dataset (imported
real data, whose large JPEGs would take much more room decoded) gets none unless one makes
it (``mkdir DATA/.pixels``).  Deleting the folder loses nothing but decode time; where it
cannot be written (a read-only copy) readers just decode.

Entry: ``<digest[:2]>/<digest>.rgb``, an 8-byte header (height, width: little-endian uint32)
and then the H x W x 3 uint8 RGB pixels, row-major.
"""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import numpy as np

from activegeo.data.layout import decode_image
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_bytes

STORE_DIR = ".pixels"
_HEADER = struct.Struct("<II")


class PixelStore:
    """Content-addressed decoded images in ``folder`` (see the module doc)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.writable = True

    @classmethod
    def of_dataset(cls, root: str | Path) -> PixelStore | None:
        """The store of the dataset at ``root``, or None where it has no ``.pixels`` folder."""
        folder = Path(root) / STORE_DIR
        return cls(folder) if folder.is_dir() else None

    def _entry(self, digest: str) -> Path:
        return self.folder / digest[:2] / f"{digest}.rgb"

    def get(self, digest: str) -> np.ndarray | None:
        """Read-only np.uint8 (H, W, 3) stored under ``digest``, or None (absent or damaged)."""
        try:
            data = self._entry(digest).read_bytes()
        except OSError:
            return None
        if len(data) < _HEADER.size:
            return None
        h, w = _HEADER.unpack_from(data)
        if len(data) != _HEADER.size + h * w * 3:
            return None
        return np.frombuffer(data, np.uint8, offset=_HEADER.size).reshape(h, w, 3)

    def put(self, digest: str, image: np.ndarray) -> None:
        """Store ``image`` (H, W, 3) uint8 under ``digest``; a folder that cannot be written
        turns the store off for this process (readers decode as they would without it)."""
        if not self.writable:
            return
        try:
            atomic_write_bytes(self._entry(digest),
                               _HEADER.pack(*image.shape[:2]) + np.ascontiguousarray(image).tobytes())
        except OSError:
            self.writable = False

    def load(self, path: Path, expected_wh: tuple[int, int] | None = None) -> tuple[np.ndarray, bool]:
        """The pixels of image file ``path`` -> (np.uint8 (H, W, 3), whether it was decoded);
        errors as :func:`~activegeo.data.layout.decode_image` (a missing, corrupt or
        wrong-sized file), the store's copy used where the file's bytes have one."""
        try:
            data = path.read_bytes()
        except OSError:
            return decode_image(path, expected_wh), True  # missing: the decoder says so
        digest = hashlib.sha256(data).hexdigest()
        image = self.get(digest)
        if image is None:
            image = decode_image(path, expected_wh, data)
            self.put(digest, image)
            return image, True
        if expected_wh is not None and (image.shape[1], image.shape[0]) != tuple(expected_wh):
            raise UserError(f"image is {image.shape[1]}x{image.shape[0]} px, expected "
                            f"{expected_wh[0]}x{expected_wh[1]}", path)
        return image, False
