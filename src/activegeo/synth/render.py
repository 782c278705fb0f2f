"""Scene spec -> satellite image, UAV views, object-id buffers and per-target annotations.

A painter's renderer on PIL: each object is a convex prism, so its visible side faces form
one contiguous run and, drawn far to near (footprints never overlap), occlusion is right.
The ground is a textured plane warped into each view with one perspective transform; sun
shadows are polygons on the ground; lighting is Lambertian per face.  Each view gets an
exposure / colour / noise jitter so views are not pixel-clean.

Per view an 8-bit id image (0 = ground or sky, object index + 1) gives each target its
visible pixels; visibility = visible pixels / pixels of the target rendered alone (the
same polygons drawn into an empty crop, so frame truncation counts as invisible).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageChops, ImageDraw

from activegeo.geometry.boxes import normalize, xyxy_to_cxcywh
from activegeo.geometry.viewpoints import SatelliteFrame, ViewpointGrid
from activegeo.synth.scene import COLOURS, Scene

GROUND = {"grass": (88, 124, 62), "sand": (190, 170, 124)}
ROAD = (92, 92, 96)
SKY = (168, 196, 226)
TEXTURE_SPAN = 2.5           # ground texture side, in satellite extents
TEXTURE_PX = 320
AMBIENT, DIFFUSE = 0.45, 0.55


@dataclass
class RenderedScene:
    """``satellite``: RGB (S, S); ``views``: M RGB images (U, U), index = view id - 1;
    ``targets``: one annotation dict per target (the ``annotations.jsonl`` fields but
    ``scene``); ``id_buffers``: M uint8 (U, U) arrays, object index + 1, 0 = background."""

    satellite: Image.Image
    views: list[Image.Image]
    targets: list[dict]
    id_buffers: list[np.ndarray]


def _hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (k, 2) of points (n, 2), counter-clockwise (monotone chain)."""
    pts = sorted(map(tuple, np.round(points, 6)))

    def chain(seq):
        out: list[tuple] = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


def _shade(rgb, normal: np.ndarray, sun: np.ndarray) -> tuple[int, int, int]:
    k = AMBIENT + DIFFUSE * max(0.0, float(normal @ sun))
    return tuple(int(min(255, c * k)) for c in rgb)


class _Geometry:
    """View-independent arrays of a scene: all vertices in one array for batched projection."""

    def __init__(self, scene: Scene):
        sun = scene.sun / np.linalg.norm(scene.sun)
        verts, self.spans, self.side_colours, self.top_colours = [], [], [], []
        mids, normals, self.face_owner = [], [], []
        shadows = []
        off = 0
        for o in scene.objects:
            fp = o.footprint
            n = len(fp)
            verts += [np.c_[fp, np.zeros(n)], np.c_[fp, np.full(n, o.height)]]
            self.spans.append((off, n))
            off += 2 * n
            edge = np.roll(fp, -1, axis=0) - fp
            nrm = np.c_[edge[:, 1], -edge[:, 0]] / np.linalg.norm(edge, axis=1, keepdims=True)
            mids.append(fp + edge / 2)
            normals.append(nrm)
            self.face_owner += [o.index] * n
            rgb = COLOURS[o.colour]
            self.side_colours.append([_shade(rgb, np.r_[v, 0.0], sun) for v in nrm])
            self.top_colours.append(_shade(rgb, np.array([0.0, 0.0, 1.0]), sun))
            shift = -o.height * sun[:2] / max(sun[2], 0.2)
            shadows.append(_hull(np.r_[fp, fp + shift]))
        self.shadow_spans = []
        for h in shadows:
            verts.append(np.c_[h, np.zeros(len(h))])
            self.shadow_spans.append((off, len(h)))
            off += len(h)
        self.verts = np.concatenate(verts)
        self.mids = np.concatenate(mids)
        self.normals = np.concatenate(normals)
        self.centres = np.array([o.centre for o in scene.objects])
        self.heights = np.array([o.height for o in scene.objects])
        self.face_start = np.cumsum([0] + [n for _, n in self.spans])[:-1]


def _ground_texture(scene: Scene, geo: _Geometry, rng: np.random.Generator,
                    shadows: bool) -> Image.Image:
    cfg = scene.config
    base = np.array(GROUND[cfg.ground], float)
    low = Image.fromarray(rng.integers(0, 256, size=(10, 10, 3), dtype=np.uint8))
    low = np.asarray(low.resize((TEXTURE_PX, TEXTURE_PX), Image.BILINEAR), float) / 255 - 0.5
    fine = rng.normal(0, 6, size=(TEXTURE_PX, TEXTURE_PX, 1))
    tex = np.clip(base + 40 * low + fine, 0, 255).astype(np.uint8)
    img = Image.fromarray(tex)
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
    for start, n in geo.shadow_spans if shadows else []:
        pts = geo.verts[start:start + n, :2]
        px = np.c_[(pts[:, 0] + span / 2) / m, (span / 2 - pts[:, 1]) / m]
        draw.polygon(px.ravel().tolist(), fill=shadow)
    return img


def _jitter(img: Image.Image, rng: np.random.Generator, noise: Image.Image, amp: int):
    """Per-image exposure, colour gain / offset (one LUT) and additive noise."""
    gain = math.exp(rng.normal(0, 0.12)) * np.exp(rng.normal(0, 0.06, size=3))
    shift = rng.normal(0, 5, size=3)
    lut = np.clip(np.arange(256)[None, :] * gain[:, None] + shift[:, None], 0, 255)
    img = img.point(lut.astype(np.uint8).ravel().tolist())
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


def _ground_homography(pose, px: int, extent_m: float) -> tuple[np.ndarray, np.ndarray]:
    """PIL PERSPECTIVE coefficients mapping view pixels -> texture pixels, and the row
    ``r`` with ``r @ (u, v, 1)`` = world z of the pixel's ray direction (< 0: ground)."""
    f = (px / 2) / math.tan(math.radians(pose.fov_deg) / 2)
    c = px / 2
    k_inv = np.array([[1 / f, 0, -c / f], [0, 1 / f, -c / f], [0, 0, 1.0]])
    d = pose.rotation.T @ k_inv
    cx, cy, cz = pose.position
    ground = np.stack([cx * d[2] - cz * d[0], cy * d[2] - cz * d[1], d[2]])
    span = TEXTURE_SPAN * extent_m
    m = span / TEXTURE_PX
    to_tex = np.array([[1 / m, 0, span / 2 / m], [0, -1 / m, span / 2 / m], [0, 0, 1.0]])
    h = to_tex @ ground
    return (h / h[2, 2]).ravel()[:8], d[2]


def _sky_polygon(zrow: np.ndarray, px: int) -> list[float]:
    """Part of the image square whose rays point up (clip the square by a half-plane)."""
    corners = [(0.0, 0.0), (px, 0.0), (px, px), (0.0, px)]
    val = [zrow @ (x, y, 1.0) for x, y in corners]
    out: list[float] = []
    for i in range(4):
        j = (i + 1) % 4
        if val[i] >= 0:
            out += corners[i]
        if (val[i] >= 0) != (val[j] >= 0):
            t = val[i] / (val[i] - val[j])
            out += [corners[i][0] + t * (corners[j][0] - corners[i][0]),
                    corners[i][1] + t * (corners[j][1] - corners[i][1])]
    return out


def _object_polygons(uv: list[float], start: int, n: int, vis: list[bool], top: bool):
    """Flat pixel polygons of one prism: its visible side faces as (face index, coords) and
    its silhouette (None when no side faces the camera).

    The visible sides of a convex prism are one run of edges ``first..last``; the outline is
    the bottom of that run, then the top edge of the run back (camera below the roof) or
    the roof's far edges round to ``first`` (camera above it).
    """
    k = sum(vis)
    if k == 0:
        return [], None
    first = 0 if k == n else next(i for i in range(n) if vis[i] and not vis[i - 1])
    run = [(first + s) % n for s in range(k + 1)]
    bottom = [uv[2 * (start + i):2 * (start + i) + 2] for i in range(n)]
    upper = [uv[2 * (start + n + i):2 * (start + n + i) + 2] for i in range(n)]
    faces = [(i, bottom[i] + bottom[j] + upper[j] + upper[i])
             for i, j in zip(run[:-1], run[1:], strict=True)]
    outline = [c for i in run for c in bottom[i]]
    back = reversed(run) if not top else [(run[-1] + s) % n for s in range(n - k + 1)]
    outline += [c for i in back for c in upper[i]]
    return faces, outline


def _alone_pixels(outline: list[float]) -> int:
    """Pixels of one silhouette drawn alone into its own crop (never clipped by a frame)."""
    xs, ys = outline[0::2], outline[1::2]
    x0, y0 = math.floor(min(xs)), math.floor(min(ys))
    img = Image.new("L", (math.ceil(max(xs)) - x0 + 2, math.ceil(max(ys)) - y0 + 2), 0)
    shifted = [c - (x0 if i % 2 == 0 else y0) for i, c in enumerate(outline)]
    ImageDraw.Draw(img).draw.draw_polygon(shifted, 1, 1)
    return img.histogram()[1]


@functools.lru_cache(maxsize=8)
def _poses(grid: ViewpointGrid) -> tuple:
    """Camera poses of a grid, computed once per process."""
    return tuple(grid.poses())


def render_scene(scene: Scene, uav_px: int = 128, sat_px: int = 128,
                 grid: ViewpointGrid | None = None, shadows: bool = True) -> RenderedScene:
    """Render ``scene``: satellite (sat_px) + every viewpoint of ``grid`` (uav_px)."""
    grid = grid or ViewpointGrid()
    rng = np.random.default_rng([scene.seed, 7])
    geo = _Geometry(scene)
    frame = SatelliteFrame(scene.config.extent_m, sat_px)
    texture = _ground_texture(scene, geo, rng, shadows)
    amp = 6
    noise = Image.fromarray(rng.integers(0, 2 * amp + 1, size=(max(uav_px, sat_px) + 24,) * 2 + (3,),
                                         dtype=np.uint8))
    satellite = _jitter(_render_satellite(scene, geo, texture, frame), rng, noise, amp)
    ground_rgb = GROUND[scene.config.ground]
    # C-level fills with precomputed inks: ImageDraw.polygon adds ~1.5 us of Python per call
    ink = ImageDraw.Draw(Image.new("RGB", (1, 1))).draw.draw_ink
    side_inks = [[ink(c) for c in cols] for cols in geo.side_colours]
    top_inks = [ink(c) for c in geo.top_colours]
    sky_ink = ink(SKY)

    poses = _poses(grid)
    pos = np.stack([p.position for p in poses])                 # (M, 3)
    rot = np.stack([p.rotation for p in poses])                 # (M, 3, 3)
    cam = np.einsum("mij,mnj->mni", rot, geo.verts[None] - pos[:, None])   # (M, N, 3)
    f = (uav_px / 2) / math.tan(math.radians(grid.fov_deg) / 2)
    uv_all = cam[..., :2] / np.maximum(cam[..., 2:], 1e-6) * f + uav_px / 2
    # side face visible when the camera is on its outer side; top when the camera is above
    to_cam = pos[:, None, :2] - geo.mids[None]
    face_vis = (np.einsum("mfi,fi->mf", to_cam, geo.normals) > 0).tolist()
    top_vis = (pos[:, 2:3] > geo.heights[None]).tolist()
    dist = np.linalg.norm(pos[:, None, :2] - geo.centres[None], axis=2)
    order = np.argsort(-dist, axis=1, kind="stable").tolist()

    targets = scene.targets
    is_target = set(targets)
    n_views = grid.num_views
    vis_frac = np.zeros((len(targets), n_views))
    boxes: list[list] = [[None] * n_views for _ in targets]
    points: list[list] = [[None] * n_views for _ in targets]
    views, id_buffers = [], []
    for v in range(n_views):
        coeffs, zrow = _ground_homography(poses[v], uav_px, scene.config.extent_m)
        img = texture.transform((uav_px, uav_px), Image.PERSPECTIVE, coeffs.tolist(),
                                Image.NEAREST, fillcolor=ground_rgb)
        draw = ImageDraw.Draw(img).draw
        sky = _sky_polygon(zrow, uav_px)
        if len(sky) >= 6:
            draw.draw_polygon(sky, sky_ink, 1)
        ids = Image.new("L", (uav_px, uav_px), 0)
        idraw = ImageDraw.Draw(ids).draw
        uv = uv_all[v].ravel().tolist()
        vis_v, top_v = face_vis[v], top_vis[v]
        alone = {}
        for o in order[v]:
            start, n = geo.spans[o]
            fs = geo.face_start[o]
            faces, outline = _object_polygons(uv, start, n, vis_v[fs:fs + n], top_v[o])
            if outline is None:
                continue
            for i, poly in faces:
                draw.draw_polygon(poly, side_inks[o][i], 1)
            if top_v[o]:
                draw.draw_polygon(uv[2 * (start + n):2 * (start + 2 * n)], top_inks[o], 1)
            idraw.draw_polygon(outline, o + 1, 1)
            if o in is_target:
                alone[o] = _alone_pixels(outline)
        id_arr = np.asarray(ids)
        counts = np.bincount(id_arr.ravel(), minlength=len(scene.objects) + 1)
        for k, t in enumerate(targets):
            seen = int(counts[t + 1])
            if seen == 0:
                continue
            vis_frac[k, v] = min(1.0, seen / max(alone[t], 1))
            ys, xs = np.nonzero(id_arr == t + 1)
            xyxy = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], float)
            boxes[k][v] = [round(float(c), 5) for c in
                           xyxy_to_cxcywh(normalize(xyxy, uav_px, uav_px))]
            j = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
            points[k][v] = [float(xs[j]) + 0.5, float(ys[j]) + 0.5]
        views.append(_jitter(img, rng, noise, amp))
        id_buffers.append(id_arr)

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
    return RenderedScene(satellite, views, records, id_buffers)
