"""Scene spec -> satellite image, UAV views, object-id buffers and per-target annotations.

A painter's renderer on PIL: each object is a convex prism, so its visible side faces form
one contiguous run and, drawn far to near (footprints never overlap), occlusion is right.
The ground is a textured plane warped into each view with one perspective transform; sun
shadows are polygons on the ground; lighting is Lambertian per face.  Each view gets an
exposure / colour / noise jitter so views are not pixel-clean.

Per view an 8-bit id image (0 = ground or sky, object index + 1) gives each target its
visible pixels; visibility = visible pixels / pixels of the target rendered alone (the
same silhouette drawn into an empty crop, so frame truncation counts as invisible).

Speed (~0.07 CPU s a scene at 128 px on one shared core): the polygons of all
views (faces in painter's order, silhouettes, alone crops) are built at once in numpy, per
group of objects with the same number of sides, and handed to PIL's C fill as float32
rows, so a view costs one ground warp, one fill per polygon and one LUT + noise pass; the
per-target boxes, points and pixel counts come from one pass over the stacked id buffers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageChops, ImageDraw

from activegeo.geometry.boxes import normalize, xyxy_to_cxcywh
from activegeo.geometry.viewpoints import SatelliteFrame, ViewpointGrid
from activegeo.synth.raster import (
    INK,
    TEXTURE_PX,
    TEXTURE_SPAN,
    SceneGeometry,
    alone_pixels,
    ground_homography,
    sky_polygon,
    target_pixels,
    view_polygons,
)
from activegeo.synth.scene import Scene

GROUND = {"grass": (88, 124, 62), "sand": (190, 170, 124)}
ROAD = (92, 92, 96)
SKY = (168, 196, 226)


@dataclass
class RenderedScene:
    """``satellite``: RGB (S, S); ``views``: M RGB images (U, U), index = view id - 1;
    ``targets``: one annotation dict per target (the ``annotations.jsonl`` fields but
    ``scene``); ``id_buffers``: M uint8 (U, U) arrays, object index + 1, 0 = background."""

    satellite: Image.Image
    views: list[Image.Image]
    targets: list[dict]
    id_buffers: list[np.ndarray]


def _ground_texture(scene: Scene, geo: SceneGeometry, rng: np.random.Generator,
                    shadows: bool) -> Image.Image:
    cfg = scene.config
    low = Image.fromarray(rng.integers(0, 256, size=(10, 10, 3), dtype=np.uint8))
    # base + 40 * (low / 255 - 0.5) + fine, in place: temporaries of this size cost more
    tex = np.asarray(low.resize((TEXTURE_PX, TEXTURE_PX), Image.BILINEAR), float)
    tex /= 255
    tex -= 0.5
    tex *= 40
    tex += np.array(GROUND[cfg.ground], float)
    tex += rng.normal(0, 6, size=(TEXTURE_PX, TEXTURE_PX, 1))
    img = Image.fromarray(np.clip(tex, 0, 255, out=tex).astype(np.uint8))
    draw = ImageDraw.Draw(img)
    span = TEXTURE_SPAN * cfg.extent_m
    m = span / TEXTURE_PX
    for x, y, ang, width in scene.roads:
        d = np.array([math.sin(ang), math.cos(ang)]) * span
        nrm = np.array([math.cos(ang), -math.sin(ang)]) * width / 2
        c = np.array([x, y])
        quad = np.stack([c - d - nrm, c + d - nrm, c + d + nrm, c - d + nrm])
        px = np.c_[(quad[:, 0] + span / 2) / m, (span / 2 - quad[:, 1]) / m]
        draw.polygon(px.ravel().tolist(), fill=ROAD)
    # shadows are view-independent ground marks: warped into every view with the ground
    shadow = tuple(int(c * 0.55) for c in GROUND[cfg.ground])
    for pts in geo.shadows if shadows else []:
        px = np.c_[(pts[:, 0] + span / 2) / m, (span / 2 - pts[:, 1]) / m]
        draw.polygon(px.ravel().tolist(), fill=shadow)
    return img


def _lut(img: Image.Image, table: list[int]) -> Image.Image:
    """``img.point(table)`` for an 8-bit table: the core call, as Image.point() rounds
    every entry in Python first (~0.1 ms for an RGB table)."""
    return img._new(img.im.point(table, None))


def _jitter(img: Image.Image, rng: np.random.Generator, noise: Image.Image, amp: int):
    """Per-image exposure, colour gain / offset (one LUT) and additive noise."""
    gain = math.exp(rng.normal(0, 0.12)) * np.exp(rng.normal(0, 0.06, size=3))
    shift = rng.normal(0, 5, size=3)
    lut = np.clip(np.arange(256)[None, :] * gain[:, None] + shift[:, None], 0, 255)
    img = _lut(img, lut.astype(np.uint8).ravel().tolist())
    w = img.size[0]
    ox, oy = (int(v) for v in rng.integers(0, noise.size[0] - w + 1, size=2))
    return ImageChops.add(img, noise.crop((ox, oy, ox + w, oy + w)), scale=1.0, offset=-amp)


def _render_satellite(scene, geo, texture, frame: SatelliteFrame) -> Image.Image:
    span = TEXTURE_SPAN * scene.config.extent_m
    m = span / TEXTURE_PX
    lo = (span - scene.config.extent_m) / 2 / m
    hi = lo + scene.config.extent_m / m
    img = texture.resize((frame.image_px, frame.image_px), Image.BILINEAR, box=(lo, lo, hi, hi))
    draw = ImageDraw.Draw(img)
    for o in scene.objects:
        draw.polygon(frame.world_to_pixel(o.footprint).ravel().tolist(),
                     fill=geo.top_colours[o.index])
    return img


def render_scene(scene: Scene, uav_px: int = 128, sat_px: int = 128,
                 grid: ViewpointGrid | None = None, shadows: bool = True) -> RenderedScene:
    """Render ``scene``: satellite (sat_px) + every viewpoint of ``grid`` (uav_px)."""
    grid = grid or ViewpointGrid()
    rng = np.random.default_rng([scene.seed, 7])
    geo = SceneGeometry(scene)
    frame = SatelliteFrame(scene.config.extent_m, sat_px)
    texture = _ground_texture(scene, geo, rng, shadows)
    amp = 6
    noise = Image.fromarray(rng.integers(0, 2 * amp + 1, size=(max(uav_px, sat_px) + 24,) * 2 + (3,),
                                         dtype=np.uint8))
    satellite = _jitter(_render_satellite(scene, geo, texture, frame), rng, noise, amp)
    ground_rgb = GROUND[scene.config.ground]
    sky_ink = INK(SKY)

    poses = grid.poses()
    pos = np.stack([p.position for p in poses])                 # (M, 3)
    rot = np.stack([p.rotation for p in poses])                 # (M, 3, 3)
    cam = np.einsum("mij,mnj->mni", rot, geo.verts[None] - pos[:, None])   # (M, N, 3)   # (M, N, 3)
    f = (uav_px / 2) / math.tan(math.radians(grid.fov_deg) / 2)
    uv = cam[..., :2] / np.maximum(cam[..., 2:], 1e-6) * f + uav_px / 2
    # side face visible when the camera is on its outer side; top when the camera is above
    to_cam = pos[:, None, :2] - geo.mids[None]
    face_vis = np.einsum("mfi,fi->mf", to_cam, geo.normals) > 0
    top_vis = pos[:, 2:3] > geo.heights[None]
    dist = np.linalg.norm(pos[:, None, :2] - geo.centres[None], axis=2)
    order = np.argsort(-dist, axis=1, kind="stable")
    polys = view_polygons(geo, uv, face_vis, top_vis, order)

    n_views = grid.num_views
    targets = scene.targets
    target_lut = [0] * 256
    for k, t in enumerate(targets):
        target_lut[t + 1] = k + 1
    ids = np.empty((n_views, uav_px, uav_px), np.uint8)
    slots = np.empty_like(ids)
    views = []
    fill_at = outline_at = 0
    for v in range(n_views):
        coeffs, zrow = ground_homography(poses[v], uav_px, scene.config.extent_m)
        img = texture.transform((uav_px, uav_px), Image.PERSPECTIVE, coeffs.tolist(),
                                Image.NEAREST, fillcolor=ground_rgb)
        draw = ImageDraw.Draw(img).draw
        sky = sky_polygon(zrow, uav_px)
        if len(sky) >= 6:
            draw.draw_polygon(sky, sky_ink, 1)
        end = polys.fill_end[v]
        for xy, ink in zip(polys.fills[fill_at:end], polys.inks[fill_at:end], strict=True):
            draw.draw_polygon(xy, ink, 1)
        id_img = Image.new("L", (uav_px, uav_px), 0)
        idraw = ImageDraw.Draw(id_img).draw
        end = polys.outline_end[v]
        for xy, oid in zip(polys.outlines[outline_at:end], polys.outline_ids[outline_at:end],
                           strict=True):
            idraw.draw_polygon(xy, oid, 1)
        fill_at, outline_at = polys.fill_end[v], polys.outline_end[v]
        ids[v] = np.asarray(id_img)
        slots[v] = np.asarray(_lut(id_img, target_lut))
        views.append(_jitter(img, rng, noise, amp))

    counts, pairs, pix_boxes, pix_points = target_pixels(slots, len(targets))
    obj = np.asarray(targets)[pairs[:, 1]]
    alone = alone_pixels(polys.sil[pairs[:, 0], obj], polys.sil_len[pairs[:, 0], obj],
                          polys.sil_box[pairs[:, 0], obj])
    vis_frac = np.zeros((len(targets), n_views))
    boxes: list[list] = [[None] * n_views for _ in targets]
    points: list[list] = [[None] * n_views for _ in targets]
    norm_boxes = xyxy_to_cxcywh(normalize(pix_boxes, uav_px, uav_px)).tolist()
    for (v, k), box, point, n_alone in zip(pairs.tolist(), norm_boxes, pix_points.tolist(),
                                           alone.tolist(), strict=True):
        vis_frac[k, v] = min(1.0, counts[v, k] / max(n_alone, 1))
        boxes[k][v] = [round(c, 5) for c in box]
        points[k][v] = point

    def sat_box(i: int) -> list[float]:
        p = frame.world_to_pixel(scene.objects[i].footprint)
        return [round(float(c), 3) for c in (*p.min(axis=0), *p.max(axis=0))]

    records = []
    for k, t in enumerate(targets):
        obj = scene.objects[t]
        records.append({
            "target": k, "sat_box": sat_box(t), "text": scene.texts[k],
            "views": boxes[k], "visibility": [round(float(x), 4) for x in vis_frac[k]],
            "points": points[k], "shape": obj.shape, "colour": obj.colour,
            "lookalike_sat_boxes": [sat_box(i) for i in scene.lookalikes(t)],
        })
    return RenderedScene(satellite, views, records, list(ids))
