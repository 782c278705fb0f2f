"""Contact sheet of one scene (``activegeo data show``), for a person to look at.

Left: the satellite image with every target's ``sat_box`` (3 px, labelled ``t<id>``) and its
look-alikes (thin, same colour).  Right: every view in ring rows (one row per ring, azimuth
order), each with every visible target's box and point drawn and the target's visibility
printed below it; unavailable views are grey.  Below: one legend line per target.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from activegeo.data.dataset import GeoDataset
from activegeo.geometry.boxes import cxcywh_to_xyxy
from activegeo.utils.io import atomic_path

COLOURS = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200),
           (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230)]
BACKGROUND = (32, 32, 32)
UNAVAILABLE = (80, 80, 80)
TEXT = (235, 235, 235)
PAD = 4
LINE = 11          # caption line height, px
TITLE = 16         # title strip height, px
MIN_TILE = 96      # views are enlarged by an integer factor to at least this side
SAT_SIDE = 384     # the satellite is enlarged by an integer factor to about this side
PER_LINE = 2       # visibility captions per line under a view


def _font(size: int = 10):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _scaled(image: np.ndarray, factor: int) -> Image.Image:
    im = Image.fromarray(image)
    return im.resize((im.width * factor, im.height * factor), Image.NEAREST)


def sheet_layout(uav_px: int, sat_px: int, num_views: int, azimuths_per_ring: int | None,
                 num_targets: int) -> dict:
    """Pixel layout of a sheet: tile and satellite sides, grid shape and the total size."""
    tile = uav_px * max(1, math.ceil(MIN_TILE / uav_px))
    sat = sat_px * max(1, round(SAT_SIDE / sat_px))
    cols = azimuths_per_ring or math.ceil(math.sqrt(num_views))
    rows = math.ceil(num_views / cols)
    caption = LINE * (1 + math.ceil(num_targets / PER_LINE))
    cell_h = tile + caption + PAD
    width = PAD + sat + PAD + cols * (tile + PAD)
    height = TITLE + max(sat + PAD, rows * cell_h) + num_targets * LINE + PAD
    return {"tile": tile, "sat": sat, "cols": cols, "rows": rows, "cell_h": cell_h,
            "size": (width, height)}


def contact_sheet(root: str | Path, split: str, scene: str, out_png: str | Path) -> Path:
    """Write the contact sheet of ``scene`` of ``split`` to ``out_png`` (atomically)."""
    ds = GeoDataset(root, split)
    targets = ds.targets_of(scene)
    sat_img = ds.load_satellite(scene)
    available = ds.available_views(scene)
    uav_px = (ds.uav_size(scene) or (MIN_TILE, MIN_TILE))[0]
    grid = ds.grid
    lay = sheet_layout(uav_px, sat_img.shape[1], ds.num_views,
                       grid.azimuths_per_ring if grid else None, len(targets))
    tile, cols = lay["tile"], lay["cols"]
    font = _font()
    sheet = Image.new("RGB", lay["size"], BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    draw.text((PAD, 2), f"{Path(root).name} / {split} / {scene}: {len(targets)} targets, "
              f"{int(available.sum())}/{ds.num_views} views available", fill=TEXT, font=font)

    # satellite with target and look-alike boxes
    sat_scale = lay["sat"] / sat_img.shape[1]
    sheet.paste(_scaled(sat_img, round(sat_scale)), (PAD, TITLE))
    for k, t in enumerate(targets):
        colour = COLOURS[k % len(COLOURS)]
        for box in t.lookalike_sat_boxes if t.lookalike_sat_boxes is not None else []:
            draw.rectangle(_shift(box * sat_scale, PAD, TITLE), outline=colour, width=1)
        x0, y0, x1, y1 = _shift(t.sat_box * sat_scale, PAD, TITLE)
        draw.rectangle((x0, y0, x1, y1), outline=colour, width=3)
        # label on a dark patch so it reads on any ground colour
        label_xy = (x0, max(TITLE, y0 - LINE - 1))
        draw.rectangle(draw.textbbox(label_xy, f"t{t.target}", font=font), fill=BACKGROUND)
        draw.text(label_xy, f"t{t.target}", fill=colour, font=font)

    # views in ring rows
    grid_x = PAD + lay["sat"] + PAD
    for v in range(1, ds.num_views + 1):
        r, c = divmod(v - 1, cols)
        x, y = grid_x + c * (tile + PAD), TITLE + r * lay["cell_h"]
        if available[v - 1]:
            view = ds.load_view(scene, v)
            scale = tile / view.shape[1]
            sheet.paste(_scaled(view, round(scale)), (x, y))
        else:
            draw.rectangle((x, y, x + tile - 1, y + tile - 1), fill=UNAVAILABLE)
            draw.text((x + 4, y + 4), "n/a", fill=TEXT, font=font)
        draw.text((x, y + tile), f"v{v}", fill=TEXT, font=font)
        for k, t in enumerate(targets):
            colour = COLOURS[k % len(COLOURS)]
            box, point = t.views[v - 1], t.points[v - 1]
            if available[v - 1] and box is not None:
                draw.rectangle(_shift(cxcywh_to_xyxy(box) * tile, x, y), outline=colour, width=2)
            if available[v - 1] and point is not None:
                px, py = x + point[0] * scale, y + point[1] * scale
                draw.ellipse((px - 2, py - 2, px + 2, py + 2), fill=colour)
            line, slot = divmod(k, PER_LINE)
            draw.text((x + slot * tile // PER_LINE, y + tile + LINE * (1 + line)),
                      f"t{t.target} {t.visibility[v - 1]:.2f}", fill=colour, font=font)

    # legend: one line per target
    legend_y = lay["size"][1] - PAD - len(targets) * LINE
    for k, t in enumerate(targets):
        what = " ".join(a for a in (t.colour, t.shape) if a)
        looks = 0 if t.lookalike_sat_boxes is None else len(t.lookalike_sat_boxes)
        draw.text((PAD, legend_y + k * LINE),
                  f"t{t.target} [{what or 'target'}, {looks} look-alikes]: {t.text or '(no text)'}",
                  fill=COLOURS[k % len(COLOURS)], font=font)

    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        sheet.save(tmp, format="PNG")
    return out_png


def _shift(box: np.ndarray, dx: float, dy: float) -> tuple[float, float, float, float]:
    x0, y0, x1, y1 = (float(c) for c in box)
    return (x0 + dx, y0 + dy, x1 + dx, y1 + dy)
