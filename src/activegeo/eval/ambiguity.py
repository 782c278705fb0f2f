"""Which episodes a second view could help at all: the target's identity from geometry alone (ours).

Model-free, from ground truth and the cameras' known poses.  A view's target pixel
back-projects to a ground track on the satellite (:mod:`activegeo.geometry.pose_prior`).  A
look-alike (same shape and colour) *fits* a view when its footprint centre is no further
from that view's track than the target's own centre plus ``margin_m``.  An episode is
*ambiguous* when some look-alike fits its initial view's prompt point: the prompt's ray and
the satellite's appearance cannot tell them apart.  A later view *resolves* it when it shows
the target (it has a target point) and no look-alike that fits the initial view also fits
this view's track of the target's point: with a perfect re-identification in that view, the
two tracks leave one candidate.

Units: drone points in UAV pixels (x right, y down), satellite boxes xyxy satellite pixels,
distances in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from activegeo.geometry.boxes import xyxy_to_cxcywh
from activegeo.geometry.pose_prior import PosePrior, dist2_to_segments
from activegeo.geometry.viewpoints import SatelliteFrame


@dataclass(frozen=True)
class EpisodeAmbiguity:
    ambiguous: bool
    """A look-alike fits the initial view's prompt point."""
    resolving_views: frozenset[int]
    """Viewpoint ids (not the initial one) that resolve it; empty when not ambiguous."""


def track_distances(prior: PosePrior, view_id: int, point_px: tuple[float, float], uav_px: int,
                    world_xy: np.ndarray) -> np.ndarray:
    """Distances (K,) in metres of world points (K, 2) to the ground track of ``view_id``'s
    pixel ``point_px`` (UAV pixels of a ``uav_px``-wide image); inf where the pixel sees sky."""
    try:
        far, near = prior.ground_track(view_id, (point_px[0] / uav_px, point_px[1] / uav_px))
    except ValueError:
        return np.full(len(world_xy), np.inf)
    return np.sqrt(dist2_to_segments(np.asarray(world_xy, float), far, near - far))


def box_centres_world(boxes: np.ndarray, frame: SatelliteFrame) -> np.ndarray:
    """(K, 4) xyxy satellite pixels -> (K, 2) world xy of their centres, metres."""
    return frame.pixel_to_world(xyxy_to_cxcywh(np.asarray(boxes, float).reshape(-1, 4))[:, :2])


def _candidate_centres(target, frame: SatelliteFrame) -> np.ndarray:
    """(1 + L, 2) world xy: the target's footprint centre, then its L look-alikes'."""
    boxes = target.lookalike_sat_boxes if target.lookalike_sat_boxes is not None else np.zeros((0, 4))
    return np.concatenate([box_centres_world(target.sat_box, frame), box_centres_world(boxes, frame)])


def _fitting(prior: PosePrior, centres: np.ndarray, uav_px: int, view_id: int, point_px, margin_m: float) -> np.ndarray:
    """(L,) bool: the look-alikes (``centres[1:]``) no further from the view's track than the target + margin."""
    d = track_distances(prior, view_id, point_px, uav_px, centres)
    return d[1:] <= d[0] + margin_m


def is_ambiguous(prior: PosePrior, frame: SatelliteFrame, uav_px: int, target, initial_view: int,
                 point_px: tuple[float, float], margin_m: float = 4.0) -> bool:
    """Whether a look-alike of ``target`` fits the initial view's prompt point (UAV pixels)."""
    return bool(_fitting(prior, _candidate_centres(target, frame), uav_px, initial_view, point_px, margin_m).any())


def episode_ambiguity(prior: PosePrior, frame: SatelliteFrame, uav_px: int, target, initial_view: int,
                      point_px: tuple[float, float], available: np.ndarray,
                      margin_m: float = 4.0) -> EpisodeAmbiguity:
    """The ambiguity of one episode: ``target`` a :class:`~activegeo.data.schema.Target` (its
    ``sat_box``, ``lookalike_sat_boxes``, per-view ``points``), the initial view and its prompt
    point (UAV pixels), ``available`` (M,) bool viewpoints of the scene."""
    centres = _candidate_centres(target, frame)
    first = _fitting(prior, centres, uav_px, initial_view, point_px, margin_m)
    if not first.any():
        return EpisodeAmbiguity(False, frozenset())
    resolving = {v for v in range(1, len(available) + 1)
                 if v != initial_view and available[v - 1] and target.points[v - 1] is not None
                 and not (first & _fitting(prior, centres, uav_px, v, target.points[v - 1], margin_m)).any()}
    return EpisodeAmbiguity(True, frozenset(resolving))


STRATA = ("unambiguous", "resolvable", "unresolvable")


def stratum(amb: EpisodeAmbiguity) -> str:
    """One of :data:`STRATA`: no look-alike fits; one does and a later view resolves it; none does."""
    return "unambiguous" if not amb.ambiguous else "resolvable" if amb.resolving_views else "unresolvable"


def dataset_episode_ambiguity(ds, prior: PosePrior, episode, margin_m: float = 4.0) -> EpisodeAmbiguity:
    """:func:`episode_ambiguity` of a ``GeoDataset`` episode: its prompt point (the box centre
    where the prompt has no point), the scene's image sizes and available views."""
    point = episode.point if episode.point is not None else tuple(xyxy_to_cxcywh(np.asarray(episode.box, float))[:2])
    frame = SatelliteFrame(prior.extent_m, ds.satellite_size(episode.scene)[0])
    return episode_ambiguity(prior, frame, ds.uav_size(episode.scene)[0], ds.target(episode.scene, episode.target),
                             episode.initial_view, point, ds.available_views(episode.scene), margin_m)


def ambiguous_samples(ds, samples: list[tuple[str, int, int]], prior: PosePrior, margin_m: float = 4.0) -> list[int]:
    """Indices of the ``(scene, target id, view id)`` training samples of a ``GeoDataset`` whose
    target point in that view has a look-alike on its ground track (:func:`is_ambiguous`)."""
    out = []
    for i, (scene, target_id, view) in enumerate(samples):
        t = ds.target(scene, target_id)
        point = t.points[view - 1]
        frame = SatelliteFrame(prior.extent_m, ds.satellite_size(scene)[0])
        if point is not None and is_ambiguous(prior, frame, ds.uav_size(scene)[0], t, view, point, margin_m):
            out.append(i)
    return out


@dataclass(frozen=True)
class PaidStrata:
    """:func:`keep_where_views_pay`'s answer: the combined policy's mIoU and mean views, and
    the strata where it follows the run."""

    miou: float
    views: float
    kept: tuple[str, ...]


def keep_where_views_pay(strata: np.ndarray, ref_iou: np.ndarray, ref_views: np.ndarray,
                         run_iou: np.ndarray, run_views: np.ndarray, lam: float) -> PaidStrata:
    """A cost-aware reading of two evaluations on the same episodes (all arrays (E,), aligned):
    follow ``run`` in each stratum where its extra views over ``ref`` earn more than ``lam`` a
    view (mean IoU gain > ``lam`` x mean extra views, the return GRPO maximises) and answer as
    ``ref`` elsewhere.  The best a policy that knew each episode's stratum, and nothing finer,
    could make of ``run``'s views at that cost."""
    kept = tuple(s for s in STRATA if (m := strata == s).any()
                 and (run_iou[m] - ref_iou[m]).mean() > lam * (run_views[m] - ref_views[m]).mean())
    follow = np.isin(strata, kept)
    return PaidStrata(float(np.where(follow, run_iou, ref_iou).mean()),
                      float(np.where(follow, run_views, ref_views).mean()), kept)
