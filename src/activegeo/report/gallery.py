"""Episode gallery: which episodes to show and one PNG strip per episode.

A strip is the satellite image with the ground-truth box (green) and the predicted box after
every step (coloured by step, numbered), then the initial view with the prompt drawn (point
and/or box, as the evaluation's prompt setting used them) and the chosen views in order,
each with its step's IoU underneath.  Boxes: satellite xyxy pixels (episodes.jsonl) and the
prompt box xyxy UAV pixels of the initial view (the dataset's episodes).
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import patheffects

from activegeo.data.dataset import Episode, GeoDataset
from activegeo.report.figures import DPI, save_figure
from activegeo.report.results import Evaluation
from activegeo.utils.errors import UserError

FAIL_IOU = 0.25
# strip layout in pixels: a header, then the satellite (larger) and the views side by side
HEADER_PX = 62
SAT_PX = 230
VIEW_PX = 140
GAP_PX = 10
STRIP_HEIGHT_PX = HEADER_PX + SAT_PX + 26
# one colour per step 1..7, none of them green (green is the ground truth)
STEP_COLOURS = ("#d62728", "#ff7f0e", "#e6c700", "#17becf", "#1f77b4", "#9467bd", "#e377c2")
GT_COLOUR = "#33ff33"
PROMPT_COLOUR = "#00e5ff"


@dataclass
class GalleryItem:
    """One episode to draw: its episodes.jsonl row and the dataset episode it ran."""

    row: dict
    episode: Episode

    @property
    def gain(self) -> float:
        return float(self.row["ious"][-1] - self.row["ious"][0])


def strip_size(num_views: int) -> tuple[int, int]:
    """(width, height) in pixels of the strip of an episode with ``num_views`` observations."""
    return GAP_PX + SAT_PX + num_views * (VIEW_PX + GAP_PX) + GAP_PX, STRIP_HEIGHT_PX


def join_episodes(evaluation: Evaluation, ds: GeoDataset) -> list[GalleryItem]:
    """Pair every episodes.jsonl row with its dataset episode (same id and scene)."""
    by_id = {e.episode: e for e in ds.episodes}
    items = []
    path = evaluation.path / "episodes.jsonl"
    for line, row in enumerate(evaluation.episodes, start=1):
        ep = by_id.get(row.get("episode"))
        if ep is None or ep.scene != row.get("scene"):
            raise UserError(f"episode {row.get('episode')} (scene {row.get('scene')}) is not an episode "
                            f"of split '{ds.split}' in {ds.root}", path, line)
        if not row.get("ious") or len(row["ious"]) != len(row["views"]) or len(row["boxes"]) != len(row["views"]):
            raise UserError("episode row needs one box and one IoU per view", path, line)
        items.append(GalleryItem(row, ep))
    return items


def select(items: Sequence[GalleryItem], max_items: int) -> tuple[list[GalleryItem], list[GalleryItem]]:
    """(improved, failed), at most ``max_items`` each: the largest positive gains (final -
    first IoU), and final IoUs under ``FAIL_IOU`` (lowest first, more views first); one
    episode per target before a second of any, ties broken by episode id."""
    improved = sorted((i for i in items if i.gain > 0), key=lambda i: (-i.gain, i.episode.episode))
    failed = sorted((i for i in items if i.row["ious"][-1] < FAIL_IOU),
                    key=lambda i: (i.row["ious"][-1], -len(i.row["views"]), i.episode.episode))
    return _spread(improved, max_items), _spread(failed, max_items)


def _spread(ranked: list[GalleryItem], n: int) -> list[GalleryItem]:
    """The first ``n`` of ``ranked`` taking each (scene, target) once before repeating one
    (many episodes share a target: a gallery of one target says little)."""
    seen, first, rest = set(), [], []
    for item in ranked:
        key = (item.episode.scene, item.episode.target)
        (rest if key in seen else first).append(item)
        seen.add(key)
    return (first + rest)[:n]


def _rect(ax, box, colour, width=1.5, style="-", zorder=2, outline=False):
    x0, y0, x1, y1 = (float(v) for v in box)
    patch = plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor=colour,
                          linewidth=width, linestyle=style, zorder=zorder)
    if outline:  # a dark rim keeps a light box visible on light or green ground
        patch.set_path_effects([patheffects.withStroke(linewidth=width + 1.5, foreground="black")])
    ax.add_patch(patch)


def _image_axes(ax, image: np.ndarray) -> None:
    ax.imshow(image, interpolation="nearest")
    ax.set_xlim(-0.5, image.shape[1] - 0.5)
    ax.set_ylim(image.shape[0] - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])


def draw_strip(item: GalleryItem, ds: GeoDataset, prompt: str, path: Path) -> Path:
    """Write the strip of one episode to ``path`` (size ``strip_size(num views)``)."""
    row, ep = item.row, item.episode
    views, ious, boxes = row["views"], row["ious"], row["boxes"]
    parts = set(prompt.split("+"))
    width, height = strip_size(len(views))
    fig = plt.figure(figsize=(width / DPI, height / DPI), dpi=DPI)

    def panel(x: int, size: int):  # square axes, top-left corner (x, HEADER_PX) in pixels
        return fig.add_axes([x / width, 1 - (HEADER_PX + size) / height, size / width, size / height])

    ax = panel(GAP_PX, SAT_PX)
    _image_axes(ax, ds.load_satellite(ep.scene))
    # ground truth on top (dashed), so it stays visible when the predictions converge onto it
    _rect(ax, ds.target(ep.scene, ep.target).sat_box, GT_COLOUR, width=1.8, style=(0, (3, 2)), zorder=4,
          outline=True)
    for s, box in enumerate(boxes):
        colour = STEP_COLOURS[s % len(STEP_COLOURS)]
        _rect(ax, box, colour, width=1.2)
        ax.text(box[0], box[1], str(s + 1), color=colour, fontsize=8, weight="bold", va="bottom")
    ax.set_title("satellite (GT green)", fontsize=8)
    ax.set_xlabel(f"IoU {ious[0]:.2f} → {ious[-1]:.2f}", fontsize=8)

    for s, view in enumerate(views):
        ax = panel(2 * GAP_PX + SAT_PX + s * (VIEW_PX + GAP_PX), VIEW_PX)
        _image_axes(ax, ds.load_view(ep.scene, view))
        colour = STEP_COLOURS[s % len(STEP_COLOURS)]
        for spine in ax.spines.values():
            spine.set_edgecolor(colour)
            spine.set_linewidth(2.5)
        if s == 0:
            if "B" in parts and ep.box is not None:
                _rect(ax, ep.box, PROMPT_COLOUR, width=1.2, style="--")
            if "P" in parts and ep.point is not None:
                ax.plot(*ep.point, marker="+", color=PROMPT_COLOUR, markersize=9, markeredgewidth=2)
        name = "initial" if s == 0 else f"step {s + 1}"
        ax.set_title(f"{name}: view {view}", fontsize=8, color=colour)
        ax.set_xlabel(f"IoU {ious[s]:.2f}", fontsize=8)

    text = f' — "{ep.text}"' if "L" in parts and ep.text else ""
    header = (f"episode {ep.episode} · scene {ep.scene} · target {ep.target} · "
              f"stop: {row.get('stop_reason', '?')}{text}")
    lines = textwrap.wrap(header, width=max(20, width // 6))  # ~6 px per 8 pt character
    if len(lines) > 2:  # two lines fit above the panel titles
        lines = [lines[0], lines[1][:-1] + "…"]
    fig.text(0.005, 1 - 4 / height, "\n".join(lines), fontsize=8, va="top")
    return save_figure(fig, path)
