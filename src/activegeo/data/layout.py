"""The on-disk layout shared by SynthGeo and real data (SPEC §3): names, paths that may not
leave the root, image files (found by stem, decoded whole) and the dataset's fingerprint."""

from __future__ import annotations

import hashlib
import io
import os
import re
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from activegeo.utils.errors import UserError
from activegeo.utils.io import sha256_file

FORMAT = "activegeo-dataset"
FORMAT_VERSION = 1
DEFAULT_NUM_VIEWS = 54
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")
_VIEW_NAME = re.compile(r"image-(\d+)")
MANIFEST = "manifest.json"


def check_name(name: str) -> str | None:
    """Why ``name`` is not a safe single path component (scene name), or None if it is."""
    if not name:
        return "empty name"
    if os.path.isabs(name) or name.startswith(("/", "\\")):
        return f"absolute path '{name}'"
    if ".." in Path(name).parts or name in (".", ".."):
        return f"path '{name}' contains '..'"
    if "/" in name or "\\" in name:
        return f"name '{name}' contains a path separator"
    return None


class RootGuard:
    """Checks relative paths (of a manifest) against one root: whether each stays inside it
    once symlinks are followed.  Each folder is resolved once: a manifest lists ~10^5 images
    in a few thousand folders, and resolving every path (a ``realpath`` walk each) took 6.6 s
    of every command's start on the demo's 143k."""

    def __init__(self, root: Path):
        # strings and os.path, not Path objects: this runs once per image of a manifest
        self.root = str(root)
        self.real_root = os.path.realpath(root)
        self._inside = self.real_root.rstrip(os.sep) + os.sep
        self._real_dirs: dict[str, str] = {}

    def problem(self, rel: str) -> str | None:
        """Why ``rel`` may leave the root, or None if it stays inside."""
        if not rel or os.path.isabs(rel) or rel.startswith(("/", "\\")):
            return f"absolute path '{rel}'"
        if ".." in re.split(r"[\\/]", rel):
            return f"path '{rel}' contains '..'"
        path = os.path.join(self.root, rel)
        parent, name = os.path.split(path)
        folder = self._real_dirs.get(parent)
        if folder is None:
            folder = self._real_dirs[parent] = os.path.realpath(parent)
        # what realpath(path) gives: the folder's real path, then the name unless it is a link
        real = os.path.realpath(path) if os.path.islink(path) else os.path.join(folder, name)
        if real != self.real_root and not real.startswith(self._inside):
            return f"path '{rel}' leaves the dataset root"
        return None


def find_image(folder: Path, stem: str) -> Path | None:
    """``folder/stem`` with one of the accepted extensions, or None."""
    for ext in IMAGE_EXTENSIONS:
        for candidate in (folder / (stem + ext), folder / (stem + ext.upper())):
            if candidate.is_file():
                return candidate
    return None


def list_views(folder: Path) -> dict[int, str]:
    """View id -> file name for University-1652-style ``image-NN.{png,jpg,jpeg}`` in ``folder``."""
    found: dict[int, str] = {}
    for name in os.listdir(folder):
        stem, ext = os.path.splitext(name)
        if ext.lower() in IMAGE_EXTENSIONS and (match := _VIEW_NAME.fullmatch(stem)):
            view_id = int(match.group(1))
            if view_id in found:
                raise UserError(f"two files for view {view_id}: {found[view_id]}, {name}", folder)
            found[view_id] = name
    return found


def image_size(path: Path) -> tuple[int, int]:
    """(W, H) from the image header, without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except Image.DecompressionBombError as exc:  # a header claiming billions of pixels
        raise UserError(f"image refused ({exc})", path) from None
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError):
        raise UserError("corrupt or unreadable image", path) from None


def decode_image(path: Path, expected_wh: tuple[int, int] | None = None, data: bytes | None = None) -> np.ndarray:
    """Decode an image file fully -> np.uint8 (H, W, 3) RGB; UserError if corrupt or truncated.
    ``data``: the file's bytes, already read (errors still name ``path``)."""
    if data is None and not path.is_file():
        raise UserError("image file is missing", path)
    try:
        with Image.open(path if data is None else io.BytesIO(data)) as im:
            # the header's size, before decoding: a wrong (or absurd) size never gets decoded
            if expected_wh is not None and tuple(im.size) != tuple(expected_wh):
                raise UserError(f"image is {im.size[0]}x{im.size[1]} px, expected "
                                f"{expected_wh[0]}x{expected_wh[1]}", path)
            im.load()  # raises on truncated data (PIL decodes lazily)
            arr = np.array(im.convert("RGB"), dtype=np.uint8)  # writable copy
    except UnidentifiedImageError:
        raise UserError("corrupt or truncated image (unknown format)", path) from None
    except Image.DecompressionBombError as exc:
        raise UserError(f"image refused ({exc})", path) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise UserError(f"corrupt or truncated image ({exc})", path) from None
    return arr


def dataset_fingerprint(root: str | Path) -> str:
    """sha256 naming a dataset's content: of ``manifest.json`` (which holds every file's
    checksum) or, without one, of every split's ``annotations.jsonl`` and ``episodes.jsonl``."""
    root = Path(root)
    if (root / MANIFEST).is_file():
        return sha256_file(root / MANIFEST)
    files = sorted(p for name in ("annotations.jsonl", "episodes.jsonl") for p in root.glob(f"*/{name}"))
    if not files:
        raise UserError("neither a dataset, a training run nor an oracle run", root)
    digest = hashlib.sha256()
    for p in files:
        digest.update(f"{p.relative_to(root).as_posix()}:{sha256_file(p)}\n".encode())
    return digest.hexdigest()
