"""Scene geometry -> the polygons of every view: prisms projected by each camera, faces in
painter's order, silhouettes and alone crops, built at once in numpy per group of objects
with the same number of sides; and the per-target pixels of the stacked id buffers."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from activegeo.synth.scene import COLOURS, Scene

TEXTURE_SPAN = 2.5           # ground texture side, in satellite extents
TEXTURE_PX = 320
AMBIENT, DIFFUSE = 0.45, 0.55



def convex_hull(points: np.ndarray) -> np.ndarray:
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


# C-level fills take PIL's packed ink; ImageDraw.polygon would add ~1.5 us of Python per call
INK = ImageDraw.Draw(Image.new("RGB", (1, 1))).draw.draw_ink


class PrismGroup:
    """Objects with the same side count ``n``: ``objects`` (G,) indices, ``start`` (G,) the
    row of each one's first vertex in ``SceneGeometry.verts`` (n bottom then n top vertices)
    and ``faces`` (G, n) its side-face rows (face i joins vertices i and i + 1)."""

    def __init__(self, objects: np.ndarray, n: int, vert_start: np.ndarray,
                 face_start: np.ndarray):
        self.objects, self.n = objects, n
        self.start = vert_start[objects]
        self.faces = face_start[objects][:, None] + np.arange(n)


class SceneGeometry:
    """View-independent arrays of a scene (F side faces, one per footprint vertex):
    ``verts`` (2F, 3), per object its n bottom then n top vertices, for batched
    projection; face ``normals`` / ``mids`` (F, 2) and ``side_inks`` (F,); per object
    ``top_colours`` / ``top_inks``, ``centres`` (O, 2), ``heights`` (O,); ``shadows``: one
    ground polygon (k, 2) per object; the objects grouped by side count."""

    def __init__(self, scene: Scene):
        objs = scene.objects
        sun = scene.sun / np.linalg.norm(scene.sun)
        sides = np.array([len(o.footprint) for o in objs])
        fp = np.concatenate([o.footprint for o in objs])
        self.face_start = np.cumsum(sides) - sides
        owner = np.repeat(np.arange(len(objs)), sides)
        ahead = np.arange(len(fp)) + 1
        ahead[self.face_start + sides - 1] = self.face_start          # last edge closes the loop
        edge = fp[ahead] - fp
        self.normals = np.stack([edge[:, 1], -edge[:, 0]], 1) / np.linalg.norm(edge, axis=1, keepdims=True)
        self.mids = fp + edge / 2
        self.heights = np.array([o.height for o in objs])
        self.centres = np.array([o.centre for o in objs])
        vert_start = 2 * self.face_start
        bottom = np.arange(len(fp)) + self.face_start[owner]
        self.verts = np.zeros((2 * len(fp), 3))
        self.verts[bottom, :2] = self.verts[bottom + sides[owner], :2] = fp
        self.verts[bottom + sides[owner], 2] = self.heights[owner]

        rgb = np.array([COLOURS[o.colour] for o in objs], float)
        lit = AMBIENT + DIFFUSE * np.maximum(0.0, self.normals[:, 0] * sun[0]
                                             + self.normals[:, 1] * sun[1])
        side = np.minimum(255, rgb[owner] * lit[:, None]).astype(int)
        top = np.minimum(255, rgb * (AMBIENT + DIFFUSE * max(0.0, sun[2]))).astype(int)
        self.side_inks = np.array([INK(tuple(c)) for c in side.tolist()])
        self.top_colours = [tuple(c) for c in top.tolist()]
        self.top_inks = np.array([INK(c) for c in self.top_colours])
        self.shadows = []
        for o, start, n in zip(objs, self.face_start, sides, strict=True):
            f = fp[start:start + n]
            self.shadows.append(convex_hull(np.concatenate([f, f - o.height * sun[:2] / max(sun[2], 0.2)])))
        self.groups = [PrismGroup(np.flatnonzero(sides == n), int(n), vert_start, self.face_start)
                       for n in np.unique(sides)]


def ground_homography(pose, px: int, extent_m: float) -> tuple[np.ndarray, np.ndarray]:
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


def sky_polygon(zrow: np.ndarray, px: int) -> list[float]:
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


def group_polygons(g: PrismGroup, uvf: np.ndarray, n_verts: int, face_vis: np.ndarray,
                    top_vis: np.ndarray, side_inks: np.ndarray):
    """Pixel polygons of one group's prisms (G objects, n sides) in every view (M).

    The visible sides of a convex prism are one run of faces ``first..first+k-1``; its
    silhouette is the bottom of that run, then the top edge of the run back (camera below
    the roof) or the roof's far edges round to ``first`` (camera above it).

    ``uvf`` (M * n_verts, 2): every vertex projected into every view, view-major.  Returns
    ``in_run`` (M, G, n) (slot s holds the run's s-th face), the visible side faces in slot
    order as ``quads`` (K1, 8) with ``inks`` (K1,), ``roof_vis`` (M, G) and the visible
    ``roofs`` (K2, 2n), the silhouettes ``sil`` (M, G, 4n + 4), padded with their last
    vertex, and ``sil_len`` (M, G) their coordinate counts (0: no side faces the camera).
    """
    n = g.n
    vis = face_vis[:, g.faces]
    above = top_vis[:, g.objects]
    k = vis.sum(-1)
    first = (vis & ~np.roll(vis, 1, axis=-1)).argmax(-1)          # 0 when all face it
    steps = np.arange(n)
    run = (first[..., None] + steps) % n
    in_run = steps < k[..., None]
    # vertex rows: bottom vertex j of an object in view v at base + j, its top one at + n
    base = (np.arange(len(vis)) * n_verts)[:, None, None] + g.start[None, :, None]
    here, ahead = (base + run)[in_run], (base + (run + 1) % n)[in_run]
    quads = np.concatenate([uvf[here], uvf[ahead], uvf[ahead + n], uvf[here + n]], axis=1)
    inks = side_inks[(g.faces[:, :1] + run)[in_run]]
    roof_vis = above & (k > 0)
    roofs = uvf[(base + n + steps)[roof_vis]].reshape(-1, 2 * n)

    p = np.arange(2 * n + 2)
    fk, kk, up_above = first[..., None], k[..., None], above[..., None]
    n_bottom = kk + 1
    n_upper = np.where(up_above, n - kk + 1, n_bottom)
    q = np.clip(p - n_bottom, 0, n_upper - 1)
    upper = np.where(up_above, fk + kk + q, fk + kk - q) % n
    rows = np.where(p < n_bottom, (fk + p) % n, n + upper)
    sil = uvf[base + rows].reshape(*rows.shape[:2], -1)
    sil_len = np.where(k > 0, 2 * (n_bottom + n_upper)[..., 0], 0)
    return in_run, quads, inks, roof_vis, roofs, sil, sil_len


@dataclass
class ViewPolygons:
    """Every polygon of every view, as float32 pixel coordinate rows (x0, y0, x1, ...).

    PIL's polygon fill reads a float32 buffer directly, so no Python float lists are made
    (float64 lists cost ~12 ms a scene; float32 moves a vertex by < 1e-5 px, which in a
    64-scene build changed 2-3 pixels in 2 of 3,456 views against float64).
    ``fills`` / ``inks``: side faces and roofs of all views, far to near, view v ending at
    ``fill_end[v]``; ``outlines`` / ``outline_ids`` (object index + 1): the silhouettes for
    the id buffer in the same order, view v ending at ``outline_end[v]``.  ``sil`` (M, O,
    C), ``sil_len`` (M, O) coordinate counts and ``sil_box`` (M, O, 4) xyxy float pixels:
    every object's silhouette in every view."""

    fills: list
    inks: list
    fill_end: list
    outlines: list
    outline_ids: list
    outline_end: list
    sil: np.ndarray
    sil_len: np.ndarray
    sil_box: np.ndarray


def view_polygons(geo: SceneGeometry, uv: np.ndarray, face_vis: np.ndarray, top_vis: np.ndarray,
              order: np.ndarray) -> ViewPolygons:
    """All polygons of all views from the projected vertices ``uv`` (M, N, 2), the face and
    roof visibility (M, F) / (M, O) and ``order`` (M, O): object indices far to near."""
    m, n_obj = order.shape
    uvf = uv.reshape(-1, 2)
    width = max(g.n for g in geo.groups) + 1                      # n side slots + roof
    slots = np.full((m, n_obj, width), -1)
    sil = np.zeros((m, n_obj, 4 * width))
    sil_len = np.zeros((m, n_obj), int)
    sil_box = np.zeros((m, n_obj, 4))
    rows: list = []
    inks: list = []
    for g in geo.groups:
        in_run, quads, q_inks, roof_vis, roofs, g_sil, g_len = group_polygons(
            g, uvf, uv.shape[1], face_vis, top_vis, geo.side_inks)
        local = np.full((m, len(g.objects), g.n + 1), -1)
        local[..., :g.n][in_run] = len(rows) + np.arange(len(quads))
        local[..., g.n][roof_vis] = len(rows) + len(quads) + np.arange(len(roofs))
        slots[:, g.objects, :g.n + 1] = local
        rows += list(quads.astype(np.float32)) + list(roofs.astype(np.float32))
        inks += [q_inks, np.broadcast_to(geo.top_inks[g.objects], roof_vis.shape)[roof_vis]]
        sil[:, g.objects, :g_sil.shape[-1]] = g_sil
        sil_len[:, g.objects] = g_len
        xs, ys = g_sil[..., 0::2], g_sil[..., 1::2]
        sil_box[:, g.objects] = np.stack([xs.min(-1), ys.min(-1), xs.max(-1), ys.max(-1)], -1)

    drawn_rows = (np.arange(m)[:, None] * n_obj + order).ravel()   # (view, object), far to near
    drawn = slots.reshape(m * n_obj, width)[drawn_rows].reshape(m, -1)
    keep = drawn >= 0
    seq = drawn[keep]
    o_len = sil_len.ravel()[drawn_rows].reshape(m, n_obj)
    shown = o_len > 0
    o_sil = sil.reshape(m * n_obj, -1)[drawn_rows[shown.ravel()]].astype(np.float32)
    return ViewPolygons(
        [rows[i] for i in seq.tolist()], np.concatenate(inks)[seq].tolist(),
        np.cumsum(keep.sum(1)).tolist(),
        [c[:k] for c, k in zip(o_sil, o_len[shown].tolist(), strict=True)],
        (order + 1)[shown].tolist(), np.cumsum(shown.sum(1)).tolist(),
        sil, sil_len, sil_box)


def alone_pixels(sil: np.ndarray, sil_len: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Pixels of each silhouette (K, C) drawn alone (never clipped by a frame): every one
    into its own crop of its box (K, 4), the crops side by side in one canvas."""
    if len(sil) == 0:
        return np.zeros(0, int)
    x0, y0 = np.floor(box[:, 0]), np.floor(box[:, 1])
    w = (np.ceil(box[:, 2]) - x0 + 2).astype(int)
    h = (np.ceil(box[:, 3]) - y0 + 2).astype(int)
    start = np.cumsum(w) - w
    shift = np.empty_like(sil)
    shift[:, 0::2] = (x0 - start)[:, None]
    shift[:, 1::2] = y0[:, None]
    canvas = Image.new("L", (int(w.sum()), int(h.max())), 0)
    draw = ImageDraw.Draw(canvas).draw
    # float64 lists: float32 would lose the sub-pixel detail at canvas offsets of 10^4 px
    for poly, k in zip((sil - shift).tolist(), sil_len.tolist(), strict=True):
        draw.draw_polygon(poly[:k], 1, 1)
    return np.add.reduceat(np.asarray(canvas).sum(axis=0), start)


def target_pixels(slots: np.ndarray, n_targets: int):
    """Visible pixels of each target in stacked target-slot buffers ``slots`` (M, U, U)
    uint8 (0 none, k + 1 target k).

    Returns ``counts`` (M, T), and for the (view, target) pairs with pixels, in
    view-major order: ``pairs`` (K, 2), ``boxes`` (K, 4) xyxy pixels (exclusive max) and
    ``points`` (K, 2) the pixel nearest the pixels' mean (first in row-major order on
    ties), as pixel centres.
    """
    m, side = slots.shape[:2]
    # targets cover a few per cent of the pixels: find non-zero 8-pixel words first
    flat = np.ascontiguousarray(slots).reshape(-1)
    if flat.size % 8:
        flat = np.concatenate([flat, np.zeros(8 - flat.size % 8, np.uint8)])
    words = np.flatnonzero(flat.view(np.uint64))
    octets = flat.reshape(-1, 8)[words]
    hit = np.flatnonzero(octets)
    flat = words[hit >> 3] * 8 + (hit & 7)
    view, pix = np.divmod(flat, side * side)
    group = (view * n_targets + octets.reshape(-1)[hit] - 1).astype(np.int16)
    counts = np.bincount(group, minlength=m * n_targets)
    order = np.argsort(group, kind="stable")                       # keeps row-major order
    group, pix = group[order], pix[order]
    y, x = np.divmod(pix, side)
    start = np.flatnonzero(np.diff(group, prepend=-1))
    size = counts[group[start]]
    boxes = np.stack([np.minimum.reduceat(x, start), np.minimum.reduceat(y, start),
                      np.maximum.reduceat(x, start) + 1, np.maximum.reduceat(y, start) + 1], 1)
    dist = ((x - np.repeat(np.add.reduceat(x, start) / size, size)) ** 2
            + (y - np.repeat(np.add.reduceat(y, start) / size, size)) ** 2)
    hits = np.flatnonzero(dist == np.repeat(np.minimum.reduceat(dist, start), size))
    nearest = hits[np.flatnonzero(np.diff(group[hits], prepend=-1))]
    points = np.stack([x[nearest], y[nearest]], 1) + 0.5
    pairs = np.stack(np.divmod(group[start].astype(int), n_targets), 1)
    return counts.reshape(m, n_targets), pairs, boxes.astype(float), points
