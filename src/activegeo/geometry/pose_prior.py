"""Where on the satellite a drone pixel can lie, from the camera's known pose (ours).

A drone camera of the viewpoint grid has a known pose (SPEC §2), so the pixel that shows the
target back-projects to a ray.  The target stands on the ground and is at most
``max_height_m`` tall, so the pixel lies on the ray between heights 0 and ``max_height_m``:
on the satellite that is a segment along the viewing direction (the *ground track*), and the
target's footprint centre lies on it or up to ``beyond_m`` past it (the visible pixel is on the
near side of the object).  :class:`PosePrior` turns a track into log-probabilities over the
satellite cells, a Gaussian tube of width ``sigma_m`` around it: one view says along which
line the target is, a second view from another azimuth says where on that line.

The same ray seen from another camera is the prompt's *epipolar band*:
:meth:`PosePrior.view_log_prior` projects the ray's stretch between heights 0 and
``max_height_m`` into a later view and scores that view's cells by their distance to it
(``band_sigma`` image widths), so re-identifying the target in the later view only has to
choose among the cells the first view allows.

The same geometry turns a later view's re-identification into evidence on the satellite
(*view tracks*, :class:`ViewTracks`): each cell of that view back-projects to its own ground
track (:meth:`PosePrior.cell_tracks`), and the view's re-id match, restricted to the band,
mixes those tracks into a log-prior that joins the first view's: a second view from another
azimuth says where on the first track the target is.

``pose_noise_deg`` (0 = the exact poses) turns the known poses into a drone's measured ones:
each ray is turned by a yaw and a pitch error ~ N(0, ``pose_noise_deg``) drawn from a hash of
(viewpoint id, pixel), so the same pixel of the same view always gets the same error and
another view an independent one (compass and gimbal errors of ~2 degrees move a track by
~4 m across and more along it at 110 m).

World frame as in :mod:`activegeo.geometry.viewpoints`: x east, y north, metres, origin at
the scene centre; the satellite is a north-up square of side ``extent_m`` centred there.
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass

import numpy as np
import torch

from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.utils.errors import UserError

VIEW_TRACKS_WEIGHT = 0.25
"""The view tracks' weight of the demo, ``reproduce`` and :class:`~activegeo.agent.Agent`: on
seed 0's val episodes 0.15 and 0.25 gain the most, 0.35 less (wrong matches weigh more; docs/experiments.md)."""


@dataclass(frozen=True)
class PosePrior:
    """Satellite-cell log-priors from (viewpoint id, pixel) pairs.

    ``sat_grid`` (rows, cols) of satellite cells, row-major like the localizer's; the
    defaults fit SynthGeo's objects (targets 3.5-9 m tall, footprints of 5-15 m)."""

    grid: ViewpointGrid
    extent_m: float
    sat_grid: tuple[int, int]
    max_height_m: float = 9.0
    beyond_m: float = 6.0
    sigma_m: float = 4.0
    band_sigma: float = 0.05
    """Epipolar band width in image widths: the later view's target point is off the first
    view's ray by up to half the object (2.5-7.5 m, 0.02-0.07 widths at 110 m)."""
    track_band_sigma: float = 0.02
    """The band's width for the view tracks' match (:class:`ViewTracks`), image widths: chosen
    on val among 0.015-0.025 (docs/experiments.md)."""
    pose_noise_deg: float = 0.0
    """Standard deviation of each ray's yaw and pitch error, degrees (0 = exact poses)."""

    def _rays(self, view_ids: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R,) 1-based viewpoint ids, (R, 2) normalized drone points (x right, y down) -> the
        cameras' positions (R, 3) and the rays' world directions (R, 3) through those points."""
        poses = [self.grid.pose(int(v)) for v in view_ids]
        f = np.array([0.5 / math.tan(math.radians(q.fov_deg) / 2) for q in poses])  # focal, image widths
        local = np.stack([(xy[:, 0] - 0.5) / f, (xy[:, 1] - 0.5) / f, np.ones(len(poses))], 1)
        rot = np.stack([q.rotation for q in poses]).reshape(-1, 3, 3)
        rays = (rot.transpose(0, 2, 1) @ local[..., None])[..., 0]
        if self.pose_noise_deg:
            rays = self._turned(view_ids, xy, rays)
        return np.stack([q.position for q in poses]).reshape(-1, 3), rays

    def _turned(self, view_ids: np.ndarray, xy: np.ndarray, rays: np.ndarray) -> np.ndarray:
        """Rays (R, 3) turned by their (viewpoint id, pixel)'s yaw and pitch errors (radians ~
        N(0, ``pose_noise_deg``)); rows with a non-finite pixel are left as they are."""
        errors = np.zeros((len(rays), 2))
        for i, (v, p) in enumerate(zip(view_ids, xy, strict=True)):
            if np.isfinite(p).all():
                key = zlib.crc32(f"{int(v)} {p[0]:.6f} {p[1]:.6f}".encode())
                errors[i] = np.random.default_rng(key).normal(0.0, math.radians(self.pose_noise_deg), 2)
        yaw, pitch = errors[:, 0], errors[:, 1]
        horiz = np.hypot(rays[:, 0], rays[:, 1])
        azimuth = np.arctan2(rays[:, 1], rays[:, 0]) + yaw
        elevation = np.arctan2(rays[:, 2], horiz) + pitch
        norm = np.linalg.norm(rays, axis=1)
        return norm[:, None] * np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                         np.sin(elevation)], 1)

    def _stretch(self, origin: np.ndarray, ray: np.ndarray) -> np.ndarray:
        """Cameras (R, 3) and downward rays (R, 3) -> the rays' points (R, 2, 3) at heights 0 and
        ``max_height_m``: where the target's visible pixel can be."""
        heights = np.array([0.0, self.max_height_m])
        return origin[:, None] + ((heights - origin[:, 2:3]) / ray[:, 2:3])[..., None] * ray[:, None]

    def ground_track(self, view_id: int, xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Viewpoint id, normalized drone-image point (x right, y down, 0..1) -> the track's
        two ends (far, near), world xy (2,) each: the ray's ground point extended ``beyond_m``
        away from the camera, and its point at ``max_height_m``."""
        origin, ray = self._rays(np.array([view_id]), np.array([xy], dtype=float))
        if ray[0, 2] >= -1e-9:
            raise ValueError(f"view {view_id}: the pixel at {tuple(xy)} looks at or above the horizon")
        ground, top = self._stretch(origin, ray)[0, :, :2]
        away = (ground - top) / max(float(np.linalg.norm(ground - top)), 1e-9)
        return ground + self.beyond_m * away, top

    def cell_centres(self) -> np.ndarray:
        """(Ns, 2) world xy of the satellite cells' centres, row-major (row 0 = north)."""
        unit = unit_cell_centres(self.sat_grid)
        return np.stack([unit[:, 0] * self.extent_m - self.extent_m / 2,
                         self.extent_m / 2 - unit[:, 1] * self.extent_m], axis=1)

    def log_prior(self, view_ids: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
        """(R,) viewpoint ids, (R, 2) normalized drone points (NaN = unknown) -> (R, Ns) float32
        log-probabilities over satellite cells (each row sums to 1 in probability); a row with
        an unknown point, or one at or above the horizon, is all zeros (adds nothing to a log-map)."""
        centres = self.cell_centres()
        out = torch.zeros(len(view_ids), len(centres))
        for i, (v, p) in enumerate(zip(view_ids.tolist(), xy.double().tolist(), strict=True)):
            if math.isnan(p[0]) or math.isnan(p[1]):
                continue
            try:
                a, b = self.ground_track(int(v), (p[0], p[1]))
            except ValueError:  # the sky: no ground point
                continue
            dist2 = dist2_to_segments(centres, a, b - a)
            out[i] = torch.log_softmax(torch.from_numpy(-dist2 / (2 * self.sigma_m**2)), 0).float()
        return out

    def view_log_prior(self, first_view: torch.Tensor, xy: torch.Tensor, cell_grid: tuple[int, int],
                       chunk: int = 1024) -> torch.Tensor:
        """The epipolar bands: (R,) viewpoint ids of the prompted views, (R, 2) their normalized
        prompt points (NaN = unknown) -> (R, M, gh * gw) float32 log-weights over the cells of
        every view 1..M of the grid (row-major, ``cell_grid`` = (gh, gw)): minus the squared
        distance of each cell centre to the ray stretch projected into that view (a segment),
        over ``2 band_sigma**2`` (0 on the band).  A row with an unknown point or a ray at or
        above the horizon, and a view with the stretch partly behind it, are all zeros (add nothing).
        Rows go ``chunk`` at a time: the float64 work per row is ~M * N * 40 bytes."""
        centres = unit_cell_centres(cell_grid)
        poses = self.grid.poses()
        out = torch.zeros(len(first_view), len(poses), len(centres))
        views, p = first_view.numpy().astype(int), xy.double().numpy()
        for lo in range(0, len(views), chunk):
            origin, ray = self._rays(views[lo : lo + chunk], p[lo : lo + chunk])
            ok = np.isfinite(ray).all(1) & (np.nan_to_num(ray[:, 2]) < -1e-9)
            ends = self._stretch(origin[ok], ray[ok]).reshape(-1, 3)  # (R' * 2, 3)
            uv, depth = zip(*(q.project(ends, 1) for q in poses), strict=True)  # M x (R' * 2, 2), (R' * 2,)
            uv = np.stack(uv, 1).reshape(-1, 2, len(poses), 2)  # (R', 2, M, 2)
            ahead = (np.stack(depth, 1).reshape(-1, 2, len(poses)) > 1e-6).all(1)  # (R', M)
            d2 = dist2_to_segments(centres, uv[:, 0], uv[:, 1] - uv[:, 0])  # (R', M, N)
            band = np.where(ahead[..., None], -d2 / (2 * self.band_sigma**2), 0.0)
            out[lo + np.flatnonzero(ok)] = torch.from_numpy(band).float()
        return out

    def cell_tracks(self, cell_grid: tuple[int, int]) -> torch.Tensor:
        """(M, gh * gw, Ns) float32: over the satellite cells, the probabilities of the track of
        every cell centre (row-major, ``cell_grid`` = (gh, gw)) of every view 1..M; a cell
        centre at or above the horizon is uniform.  Computed once per prior and grid (~0.5 s
        for 54 views of 8 x 8 cells); callers only read it."""
        return _cell_tracks(self, tuple(cell_grid))

    @property
    def track_band_scale(self) -> float:
        """How much sharper the view tracks' band is than Attn_mv's: ``(band_sigma / track_band_sigma)**2``."""
        return (self.band_sigma / self.track_band_sigma) ** 2

    def view_tracks(self, cell_grid: tuple[int, int], weight: float, head=None) -> ViewTracks:
        """The :class:`ViewTracks` of this grid's views at ``weight``, their match restricted
        by the band at ``track_band_sigma``, or read through the localizer's track ``head``
        (:class:`~activegeo.models.track_head.TrackHead`) where it has one."""
        return ViewTracks(self.cell_tracks(cell_grid), weight, self.track_band_scale, head)


@dataclass(frozen=True)
class ViewTracks:
    """A later view's re-identification as a log-prior over satellite cells (ours).

    ``cells`` (M, N, Ns): probabilities of every view cell's ground track
    (:meth:`PosePrior.cell_tracks`).  Reading view v with re-id match logits over its N cells
    and the prompt's band there (:meth:`PosePrior.view_log_prior`), the view adds
    ``weight * log(sum_c softmax(logits + band_scale * band)_c * cells[v, c])`` to the
    satellite prior of every later decode.  ``band_scale`` sharpens the band for this match
    (``(band_sigma / track_band_sigma)**2``): the matched cell's track must cross the first
    track where the ray is, while Attn_mv keeps the wider band.  ``weight`` < 1 because a wrong
    match is a confident wrong crossing (:data:`VIEW_TRACKS_WEIGHT`, chosen on val).  With a
    ``head`` (:class:`~activegeo.models.track_head.TrackHead`, ours), the head's log-probabilities
    from the logits and the band take the band-restricted match's place."""

    cells: torch.Tensor
    weight: float
    band_scale: float = 1.0
    head: torch.nn.Module | None = None

    def log_prior(self, view_ids: torch.Tensor, match_logits: torch.Tensor,
                  band: torch.Tensor | None = None) -> torch.Tensor:
        """(R,) 1-based view ids, (R, N) re-id logits over their cells, (R, N) their band
        log-weights or None -> (R, Ns) float32 weighted log-mixtures (floored at -1e4)."""
        if self.head is not None:
            # in float32 as it trained, whatever autocast the engine runs under
            with torch.no_grad(), torch.autocast(match_logits.device.type, enabled=False):
                logits = self.head(match_logits, band)  # log-probabilities: their softmax is themselves
        elif band is None:
            logits = match_logits.float()
        else:
            logits = match_logits.float() + self.band_scale * band.float()
        cells = self.cells.to(logits.device)[view_ids.to(logits.device) - 1]  # (R, N, Ns)
        mix = (torch.softmax(logits, -1)[:, None, :] @ cells)[:, 0]
        return self.weight * torch.log(mix / mix.sum(1, keepdim=True)).clamp_min(-1e4)


@functools.lru_cache(maxsize=8)
def _cell_tracks(prior: PosePrior, cell_grid: tuple[int, int]) -> torch.Tensor:
    centres = torch.from_numpy(unit_cell_centres(cell_grid))
    m, n = prior.grid.num_views, len(centres)
    views = torch.arange(1, m + 1).repeat_interleave(n)
    logp = prior.log_prior(views, centres.repeat(m, 1)).reshape(m, n, -1)
    return torch.softmax(logp, -1)  # an all-zeros (sky) row becomes uniform


def unit_cell_centres(grid: tuple[int, int]) -> np.ndarray:
    """(gh * gw, 2) centres of a (gh, gw) grid's cells in normalized image coordinates (x right,
    y down, 0..1), row-major."""
    gh, gw = grid
    ys, xs = np.meshgrid((np.arange(gh) + 0.5) / gh, (np.arange(gw) + 0.5) / gw, indexing="ij")
    return np.stack([xs.ravel(), ys.ravel()], 1)


def dist2_to_segments(points: np.ndarray, start: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Points (N, 2), segments ``start + t seg`` for t in [0, 1] (..., 2) each -> (..., N)
    squared distances of every point to every segment (a zero-length one is its start)."""
    rel = points - start[..., None, :]
    t = np.clip((rel * seg[..., None, :]).sum(-1) / np.maximum((seg**2).sum(-1), 1e-12)[..., None], 0.0, 1.0)
    return ((rel - t[..., None] * seg[..., None, :]) ** 2).sum(-1)


def satellite_extent_m(manifest: dict | None, split: str) -> float | None:
    """The satellite's side in metres of ``split``, as a SynthGeo manifest records it (the
    zero-shot split has its own generator); None when the manifest does not say (real data)."""
    config = ((manifest or {}).get("generator") or {}).get("config") or {}
    generator = config.get("zeroshot_generator" if split == "zeroshot" else "generator") or {}
    extent = generator.get("extent_m")
    return float(extent) if extent else None


def pose_prior_for(ds, sat_grid: tuple[int, int]) -> PosePrior:
    """The :class:`PosePrior` of a dataset split (a ``GeoDataset``) whose manifest records its
    viewpoint grid and satellite extent; UserError naming what is missing otherwise."""
    if not (ds.manifest or {}).get("viewpoints"):
        raise UserError("the manifest records no viewpoint grid (camera poses), which the pose prior needs",
                        ds.root)
    extent = satellite_extent_m(ds.manifest, ds.split)
    if extent is None:
        raise UserError(f"the manifest records no satellite extent for split {ds.split!r}, which the pose "
                        "prior needs", ds.root)
    return PosePrior(ds.grid, extent, tuple(sat_grid))
