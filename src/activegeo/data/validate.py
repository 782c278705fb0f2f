"""Full dataset check (``activegeo data check``): everything the reader checks cheaply on load,
plus every listed image present and decodable at its declared size and every manifest
checksum matching.  Problems are collected, one line each (``file[:line]: problem``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from activegeo.data.dataset import GeoDataset
from activegeo.data.schema import read_manifest
from activegeo.utils.errors import UserError
from activegeo.utils.io import sha256_file


@dataclass
class CheckResult:
    problems: list[str] = field(default_factory=list)
    files_checked: int = 0


def _splits(root: Path, manifest: dict | None) -> list[str]:
    if manifest is not None:
        return list(manifest["splits"])
    return sorted(p.name for p in root.iterdir() if (p / "annotations.jsonl").is_file())


def run_checks(root: str | Path) -> CheckResult:
    """Check every split of the dataset at ``root``; never raises for bad data."""
    root = Path(root)
    result = CheckResult()
    if not root.is_dir():
        result.problems.append(f"{root}: dataset folder does not exist")
        return result
    try:
        manifest = read_manifest(root)
    except UserError as exc:
        result.problems.append(str(exc))
        return result
    checked: set[Path] = set()
    if manifest is not None:
        checked.add(root / "manifest.json")
    splits = _splits(root, manifest)
    if not splits:
        result.problems.append(f"{root}: no manifest.json and no <split>/annotations.jsonl")
    for split in splits:
        _check_split(root, split, result.problems, checked)
    if manifest is not None:
        for rel, digest in sorted(manifest.get("checksums", {}).items()):
            path = root / rel
            if not path.is_file():
                result.problems.append(f"{path}: file listed in the manifest checksums is missing")
            elif sha256_file(path) != digest:
                result.problems.append(f"{path}: checksum does not match the manifest")
            checked.add(path)
    result.problems = list(dict.fromkeys(result.problems))  # the reader and loaders may repeat one
    result.files_checked = len(checked)
    return result


def _check_split(root: Path, split: str, problems: list[str], checked: set[Path]) -> None:
    try:
        ds = GeoDataset(root, split, _problems=problems)
    except UserError as exc:  # fatal for this split (no annotations, malformed JSON line, ...)
        problems.append(str(exc))
        return
    for name in ("annotations.jsonl", "episodes.jsonl"):
        if (ds.split_dir / name).is_file():
            checked.add(ds.split_dir / name)
    for scene in ds.scenes:
        loaders = [(ds.satellite_path, ds.load_satellite, ())]
        loaders += [(ds.view_path, ds.load_view, (int(v) + 1,))
                    for v in ds.available_views(scene).nonzero()[0]]
        for path_of, load, extra in loaders:
            try:
                checked.add(path_of(scene, *extra))
                load(scene, *extra)
            except UserError as exc:
                problems.append(str(exc))


def check_dataset(root: str | Path) -> list[str]:
    """All problems of the dataset at ``root``, one line each; empty when it is sound."""
    return run_checks(root).problems
