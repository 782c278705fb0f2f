"""The viewpoint grid (SPEC §2): viewpoint id <-> (ring, azimuth) <-> camera pose.

Ring r = 1..R (1 = highest elevation), azimuth index k = 0..A-1 measured from north,
clockwise, ``360/A`` degrees apart.  Viewpoint id = ``A*(r-1) + k + 1`` (1-based, like
University-1652's ``image-01`` … ``image-54``).  All cameras look at the scene centre.

World frame: x east, y north, z up, metres, origin at the scene centre on the ground.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ViewpointGrid:
    """Configurable ring/azimuth grid. Defaults: 3 rings x 18 azimuths, 45/30/15 degrees."""

    elevations_deg: tuple[float, ...] = (45.0, 30.0, 15.0)
    azimuths_per_ring: int = 18
    distance_m: float = 110.0
    """Distance from the camera to the scene centre (same for every ring)."""
    fov_deg: float = 50.0
    """Full horizontal (= vertical, square images) field of view."""

    @property
    def num_rings(self) -> int:
        return len(self.elevations_deg)

    @property
    def num_views(self) -> int:
        return self.num_rings * self.azimuths_per_ring

    def view_id(self, ring: int, azimuth_index: int) -> int:
        """(ring 1..R, azimuth index 0..A-1) -> viewpoint id 1..M."""
        if not 1 <= ring <= self.num_rings or not 0 <= azimuth_index < self.azimuths_per_ring:
            raise ValueError(f"no viewpoint at ring {ring}, azimuth index {azimuth_index}")
        return self.azimuths_per_ring * (ring - 1) + azimuth_index + 1

    def ring_azimuth(self, view_id: int) -> tuple[int, int]:
        """Viewpoint id 1..M -> (ring 1..R, azimuth index 0..A-1)."""
        if not 1 <= view_id <= self.num_views:
            raise ValueError(f"viewpoint id {view_id} outside 1..{self.num_views}")
        ring, k = divmod(view_id - 1, self.azimuths_per_ring)
        return ring + 1, k

    def azimuth_deg(self, view_id: int) -> float:
        return self.ring_azimuth(view_id)[1] * 360.0 / self.azimuths_per_ring

    def elevation_deg(self, view_id: int) -> float:
        return self.elevations_deg[self.ring_azimuth(view_id)[0] - 1]

    def camera_position(self, view_id: int) -> np.ndarray:
        """World position (3,) of the camera of ``view_id``, metres."""
        az = math.radians(self.azimuth_deg(view_id))
        el = math.radians(self.elevation_deg(view_id))
        horiz = self.distance_m * math.cos(el)
        # azimuth from north (+y), clockwise (towards +x east)
        return np.array([horiz * math.sin(az), horiz * math.cos(az), self.distance_m * math.sin(el)])

    def pose(self, view_id: int) -> CameraPose:
        """The camera of ``view_id``; computed once per grid and id (the pose prior asks for it
        per prompt and step), its arrays read-only."""
        return _pose(self, int(view_id))

    def poses(self) -> list[CameraPose]:
        return [self.pose(v) for v in range(1, self.num_views + 1)]

    def unit_directions(self) -> np.ndarray:
        """(M, 3) unit vectors from the scene centre to each camera, for angles between views."""
        pos = np.stack([self.camera_position(v) for v in range(1, self.num_views + 1)])
        return pos / np.linalg.norm(pos, axis=1, keepdims=True)

    def angle_between_deg(self) -> np.ndarray:
        """(M, M) angle in degrees flown around the centre between every pair of viewpoints."""
        d = self.unit_directions()
        return np.degrees(np.arccos(np.clip(d @ d.T, -1.0, 1.0)))


@dataclass(frozen=True)
class CameraPose:
    """A pinhole camera: ``rotation`` (3, 3) rows = camera right, down, forward in world
    coordinates; ``position`` (3,); ``fov_deg`` full field of view of a square image."""

    position: np.ndarray
    rotation: np.ndarray
    fov_deg: float = field(default=50.0)

    def project(self, points: np.ndarray, image_px: int) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coords (N, 2) (x right, y down) and depth (N,)."""
        cam = (points - self.position) @ self.rotation.T
        depth = cam[:, 2]
        f = (image_px / 2) / math.tan(math.radians(self.fov_deg) / 2)
        safe = np.where(depth > 1e-6, depth, 1e-6)
        uv = np.stack([cam[:, 0] / safe, cam[:, 1] / safe], axis=1) * f + image_px / 2
        return uv, depth


def look_at(position: np.ndarray, target: np.ndarray, fov_deg: float) -> CameraPose:
    """A camera at ``position`` looking at ``target`` with world +z up."""
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    if np.linalg.norm(right) < 1e-9:  # looking straight down: pick north as image up
        right = np.array([1.0, 0.0, 0.0])
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    return CameraPose(np.asarray(position, float), np.stack([right, down, forward]), fov_deg)


@functools.lru_cache(maxsize=4096)
def _pose(grid: ViewpointGrid, view_id: int) -> CameraPose:
    pose = look_at(grid.camera_position(view_id), np.zeros(3), grid.fov_deg)
    pose.position.setflags(write=False)
    pose.rotation.setflags(write=False)
    return pose


@dataclass(frozen=True)
class SatelliteFrame:
    """World <-> satellite pixel mapping: orthographic, north up, square of side
    ``extent_m`` centred on the scene centre, ``image_px`` pixels wide."""

    extent_m: float = 160.0
    image_px: int = 128

    @property
    def metres_per_px(self) -> float:
        return self.extent_m / self.image_px

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world x east, y north (m) -> (..., 2) pixel x right, y down."""
        xy = np.asarray(xy, float)
        px = (xy[..., 0] + self.extent_m / 2) / self.metres_per_px
        py = (self.extent_m / 2 - xy[..., 1]) / self.metres_per_px
        return np.stack([px, py], axis=-1)

    def pixel_to_world(self, pxy: np.ndarray) -> np.ndarray:
        """(..., 2) pixel -> (..., 2) world x east, y north (m)."""
        pxy = np.asarray(pxy, float)
        x = pxy[..., 0] * self.metres_per_px - self.extent_m / 2
        y = self.extent_m / 2 - pxy[..., 1] * self.metres_per_px
        return np.stack([x, y], axis=-1)
