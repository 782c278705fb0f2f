"""The report's summary figures (matplotlib; the package selects the Agg backend), each
saved atomically as a PNG of a fixed pixel size (``*_SIZE`` = (width, height) at ``DPI``).

- ``accuracy_vs_views``: mIoU and Acc@.50 against Avg. Views, one point per evaluation of a
  split, GRPO runs of one prompt setting joined in order of lambda.
- ``view_histogram_figure``: where one policy looks at steps 2 and 3, drawn on the ring
  layout of the viewpoint grid (ring r = circle of radius r, azimuth from north clockwise).
- ``iou_per_step_figure``: mIoU after each observation, one curve per policy of a group.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import PercentFormatter

from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.report.results import Evaluation
from activegeo.utils.io import atomic_path

DPI = 100
ACCURACY_SIZE = (1100, 440)
HISTOGRAM_SIZE = (640, 340)
IOU_STEP_SIZE = (560, 380)
HISTOGRAM_STEPS = (2, 3)
KIND_MARKERS = {"baseline": "o", "learned": "^", "oracle": "*"}


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as PNG at its own size (no tight bbox, so the pixel size is fixed)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    plt.close(fig)
    return path


def _figure(size: tuple[int, int], **kwargs):
    return plt.subplots(figsize=(size[0] / DPI, size[1] / DPI), dpi=DPI, **kwargs)


def group_name(group: tuple[str, str]) -> str:
    return f"{group[0]} · {group[1]}"


def point_text(e: Evaluation) -> str:
    """Label of an evaluation's point: its row name, or ``λ=…`` for an unnamed GRPO run."""
    if e.lam is not None and not e.metrics.get("label"):
        return f"λ={e.lam:g}"
    return e.label


def accuracy_vs_views(evals: Sequence[Evaluation], path: Path) -> Path:
    """Two panels (mIoU, Acc@.50) over Avg. Views for the evaluations of one split; colour =
    prompt setting, marker = policy kind; GRPO runs (metrics ``lam``) of a prompt joined in
    order of lambda.  Points that coincide share one label (names stacked); labels of nearby
    points are pushed apart, with a leader line (see :func:`label_offsets`)."""
    fig, axes = _figure(ACCURACY_SIZE, ncols=2)
    groups = list(dict.fromkeys(e.group for e in evals))
    colours = {g: plt.cm.tab10(i % 10) for i, g in enumerate(groups)}
    for ax, key, name in zip(axes, ("miou", "acc50"), ("mIoU", "Acc@.50"), strict=True):
        labels: dict[tuple[float, float], list[str]] = {}
        for g in groups:
            members = [e for e in evals if e.group == g]
            for e in members:
                xy = (round(float(e.metrics["avg_views"]), 3), round(float(e.metrics[key]), 3))
                ax.scatter(*xy, color=colours[g], marker=KIND_MARKERS[e.kind],
                           s=90 if e.kind == "oracle" else 45, edgecolor="black", linewidth=0.5, zorder=3)
                labels.setdefault(xy, []).append(point_text(e))
            grpo = sorted((e for e in members if e.lam is not None), key=lambda e: e.lam)
            if len(grpo) > 1:
                ax.plot([e.metrics["avg_views"] for e in grpo], [e.metrics[key] for e in grpo],
                        color=colours[g], linewidth=1.2, zorder=2)
        ax.set_xlabel("Avg. Views (initial view included)")
        ax.set_ylabel(name)
        ax.set_title(f"{evals[0].split}: {name} vs views")
        ax.grid(alpha=0.3)
        ax.margins(x=0.15)
        top = max(0.1, 1.2 * max(float(e.metrics[key]) for e in evals))
        ax.set_ylim(-0.04 * top, top)  # a little room below 0 so markers at 0 show whole
        _label_points(ax, labels)
    handles = [plt.Line2D([], [], color=colours[g], marker="o", linestyle="", label=f"prompt {g[1]}")
               for g in groups]
    handles += [plt.Line2D([], [], color="grey", marker=m, linestyle="", label=k)
                for k, m in KIND_MARKERS.items()]
    axes[1].legend(handles=handles, fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.subplots_adjust(left=0.06, right=0.85, bottom=0.13, top=0.91, wspace=0.22)
    return save_figure(fig, path)


LABEL_FONT = 7  # points
LABEL_COLUMN_PX = 70  # labels of points closer than this horizontally stack in one column


def label_offsets(anchors_px: np.ndarray, heights_px: np.ndarray, pad_px: float = 4.0) -> np.ndarray:
    """Vertical offsets (px) that keep stacked labels apart: anchors (n, 2) display px of the
    points, heights (n,) px of their labels.  Points whose x lie within ``LABEL_COLUMN_PX`` of
    each other form a column; in a column, from the lowest point up, each label starts at its
    point + ``pad_px`` or just above the label below it, whichever is higher."""
    offsets = np.zeros(len(anchors_px))
    order = np.lexsort((anchors_px[:, 1], anchors_px[:, 0]))
    columns: list[list[int]] = []
    for i in order:
        if columns and anchors_px[i, 0] - anchors_px[columns[-1][0], 0] <= LABEL_COLUMN_PX:
            columns[-1].append(int(i))
        else:
            columns.append([int(i)])
    for column in columns:
        top = -np.inf
        for i in sorted(column, key=lambda j: anchors_px[j, 1]):
            start = max(anchors_px[i, 1] + pad_px, top)
            offsets[i] = start - anchors_px[i, 1]
            top = start + heights_px[i]
    return offsets


def _label_points(ax, labels: dict[tuple[float, float], list[str]]) -> None:
    """Annotate each point with its names, pushed up (with a leader line) where labels would overlap."""
    if not labels:
        return
    items = list(labels.items())
    to_px = ax.figure.dpi / 72.0
    anchors = ax.transData.transform(np.array([xy for xy, _ in items], dtype=float))
    heights = np.array([len(names) * LABEL_FONT * 1.25 * to_px for _, names in items])
    for (xy, names), dy in zip(items, label_offsets(anchors, heights), strict=True):
        pushed = dy > 4.5  # above its own pad: a leader line ties the label to its point
        arrow = {"arrowstyle": "-", "linewidth": 0.5, "color": "grey"} if pushed else None
        ax.annotate("\n".join(names), xy, xytext=(4, dy / to_px), textcoords="offset points",
                    fontsize=LABEL_FONT, va="bottom", arrowprops=arrow)


def ring_layout(grid: ViewpointGrid) -> np.ndarray:
    """(M, 2) plot positions of viewpoints 1..M: ring r at radius r, azimuth from north
    (up) clockwise (towards east, right)."""
    pos = np.zeros((grid.num_views, 2))
    for v in range(1, grid.num_views + 1):
        ring, _ = grid.ring_azimuth(v)
        az = math.radians(grid.azimuth_deg(v))
        pos[v - 1] = ring * math.sin(az), ring * math.cos(az)
    return pos


def view_histogram_figure(evaluation: Evaluation, grid: ViewpointGrid, path: Path) -> Path:
    """Share of episodes choosing each viewpoint at steps 2 and 3 of ``evaluation``;
    marker area and colour grow with the share (one colour scale for both steps)."""
    hists = evaluation.metrics.get("view_histograms") or {}
    shares = {s: np.asarray(hists[str(s)], float) for s in HISTOGRAM_STEPS if str(s) in hists}
    for s, h in shares.items():
        if h.shape != (grid.num_views,):
            raise ValueError(f"step-{s} histogram has {h.size} views, the grid {grid.num_views}")
    reached = {s: sum(len(r["views"]) >= s for r in evaluation.episodes) for s in HISTOGRAM_STEPS}
    vmax = max([h.max() for h in shares.values()] + [1e-9])
    pos = ring_layout(grid)
    fig, axes = _figure(HISTOGRAM_SIZE, ncols=len(HISTOGRAM_STEPS))
    scatter = None
    for ax, step in zip(axes, HISTOGRAM_STEPS, strict=True):
        for r in range(1, grid.num_rings + 1):
            ax.add_patch(plt.Circle((0, 0), r, fill=False, color="0.8", linewidth=0.8))
        ax.scatter(pos[:, 0], pos[:, 1], s=6, color="0.75", zorder=2)
        ax.text(0, grid.num_rings + 0.35, "N", ha="center", fontsize=9, weight="bold")
        ax.set_xlim(-grid.num_rings - 0.6, grid.num_rings + 0.6)
        ax.set_ylim(-grid.num_rings - 0.6, grid.num_rings + 0.7)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel("rings from the centre: " + ", ".join(f"{e:g}°" for e in grid.elevations_deg)
                      + " elevation", fontsize=7)
        if step not in shares:
            ax.set_title(f"step {step}: no episode got there", fontsize=9)
            continue
        h = shares[step]
        used = h > 0
        scatter = ax.scatter(pos[used, 0], pos[used, 1], s=40 + 560 * h[used] / vmax, c=h[used],
                             cmap="viridis", vmin=0, vmax=vmax, edgecolor="black",
                             linewidth=0.4, zorder=3)
        for v in np.argsort(-h)[:3]:
            if h[v] > 0:
                ax.annotate(f"{v + 1}: {h[v]:.0%}", pos[v], xytext=(6, -10),
                            textcoords="offset points", fontsize=7, zorder=4,
                            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "alpha": 0.75, "lw": 0})
        ax.set_title(f"step {step} ({reached[step]} episodes)", fontsize=9)
    fig.suptitle(f"{evaluation.label} — {group_name(evaluation.group)}: view chosen", fontsize=10)
    fig.subplots_adjust(left=0.02, right=0.88, bottom=0.07, top=0.86, wspace=0.05)
    if scatter is not None:
        cax = fig.add_axes([0.9, 0.15, 0.02, 0.62])
        fig.colorbar(scatter, cax=cax, format=PercentFormatter(1.0, decimals=0))
    return save_figure(fig, path)


def iou_per_step_figure(evals: Sequence[Evaluation], path: Path) -> Path:
    """mIoU after observation s = 1..7 of every evaluation of one split/prompt group, over
    the episodes still running at s (so a curve shows who keeps looking, not a fixed set)."""
    fig, ax = _figure(IOU_STEP_SIZE)
    top = 0.0
    for i, e in enumerate(evals):
        by_step = e.metrics.get("miou_by_step") or []
        steps = [s + 1 for s, v in enumerate(by_step) if v is not None]
        values = [v for v in by_step if v is not None]
        top = max([top, *values])
        ax.plot(steps, values, marker=KIND_MARKERS[e.kind], color=plt.cm.tab10(i % 10),
                label=e.label, linewidth=1.3, markersize=5)
    ax.set_xlabel("observations so far (step)")
    ax.set_ylabel("mIoU of episodes at that step")
    ax.set_xticks(range(1, 8))
    ax.set_ylim(0, max(0.1, 1.1 * top))
    ax.set_title(group_name(evals[0].group), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.subplots_adjust(left=0.12, right=0.7, bottom=0.13, top=0.91)
    return save_figure(fig, path)
