"""What the episode engine reads and writes: episode specs, what a policy sees
(:class:`StepContext`, :class:`Privileged`) and answers (:class:`Decision`), and the
records of every step (:class:`EpisodeRecord`).  Boxes are xyxy satellite pixels."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import torch

MAX_OBSERVATIONS = 7
STOP = 0


@dataclass(frozen=True)
class EpisodeSpec:
    """What the engine needs of one episode; the prompt travels separately (a PromptBatch row)."""

    episode: int
    scene: str
    initial_view: int
    """Viewpoint id 1..M of the prompted view."""
    gt_box: tuple[float, float, float, float] | None = None
    """Target box on the satellite, xyxy pixels; None when unknown (agent use)."""
    target: int | None = None
    """Target id within the scene (bookkeeping for the records; None when unknown)."""


class Decision(NamedTuple):
    """What ``policy.decide`` may return instead of a bare action tensor."""

    actions: torch.Tensor
    """(R,) long, 0 = Stop, v = viewpoint id."""
    log_prob: torch.Tensor | None = None
    """(R,) joint log-probability of each action (learned policies), kept in the records."""
    view_gain: torch.Tensor | None = None
    """(R, M) what a privileged policy found each view would gain (the oracle: look-ahead IoU
    minus the current IoU), NaN where it scored none; kept in the records."""


def as_decision(out: torch.Tensor | Decision) -> Decision:
    """What ``policy.decide`` returned, as a :class:`Decision` (a bare tensor is its actions)."""
    return out if isinstance(out, Decision) else Decision(out)


@dataclass
class Privileged:
    """Ground-truth access for reference policies only (the oracle)."""

    gt_boxes: torch.Tensor
    """(R, 4) xyxy satellite pixels."""
    ious: torch.Tensor
    """(R,) IoU of the current box."""
    lookahead: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    """``lookahead(candidates (R, K) long view ids, valid (R, K) bool) -> (R, K) IoU`` after
    adding each candidate view to the current history (NaN where not valid)."""


@dataclass
class StepContext:
    """The decision inputs of R live episodes."""

    state: torch.Tensor
    """(R, D_state) detached localizer state embedding."""
    observed: torch.Tensor
    """(R, M) bool, True = already observed."""
    available: torch.Tensor
    """(R, M) bool, True = the viewpoint exists for this scene."""
    step: torch.Tensor
    """(R,) long, observations so far (1 after the initial view)."""
    boxes: torch.Tensor
    """(R, 4) current prediction, xyxy satellite pixels."""
    scores: torch.Tensor
    """(R,) score of the current prediction."""
    episodes: list[EpisodeSpec]
    history: list[list[int]]
    """Viewpoint ids observed so far, in order, per row."""
    privileged: Privileged | None = None


class Policy(Protocol):
    def decide(self, ctx: StepContext) -> torch.Tensor | Decision: ...


@dataclass
class DecisionRecord:
    """One decision, as SFT / GRPO need it."""

    step: int
    state: torch.Tensor
    """(D_state,) float, on CPU."""
    observed: torch.Tensor
    """(M,) bool."""
    available: torch.Tensor
    """(M,) bool."""
    action: int
    log_prob: float | None
    view_gain: torch.Tensor | None = None
    """(M,) float32 look-ahead gain of each view (NaN where not scored), when the policy gave it."""


@dataclass
class EpisodeRecord:
    episode: int
    scene: str
    target: int | None = None
    gt_box: list[float] | None = None
    """Ground-truth box, xyxy satellite pixels (None when unknown)."""
    prompt: str | None = None
    """Prompt parts the episode used, e.g. ``"P+B"`` (set by the caller that built the prompt)."""
    views: list[int] = field(default_factory=list)
    boxes: list[list[float]] = field(default_factory=list)
    """The answer after every observation, xyxy satellite pixels (the latest decode, or with a
    localizer's ``answer_overlap`` the same-object mean of the decodes)."""
    decodes: list[list[float]] = field(default_factory=list)
    """The localizer's own decode after every observation, kept only when it differs in kind
    from ``boxes`` (a localizer with an ``answer_overlap``); empty otherwise."""
    scores: list[float] = field(default_factory=list)
    ious: list[float] = field(default_factory=list)
    """IoU after every observation (empty when the ground truth is unknown)."""
    rhos: list[float] = field(default_factory=list)
    """Centre distance / satellite diagonal after every observation (empty without GT)."""
    stop_reason: str = ""
    """"policy", "limit" or "no_views_left"."""
    decisions: list[DecisionRecord] = field(default_factory=list)

    @property
    def num_views(self) -> int:
        return len(self.views)

    @property
    def final_box(self) -> list[float]:
        return self.boxes[-1]

    @property
    def final_iou(self) -> float:
        return self.ious[-1]

    def to_json(self) -> dict:
        """A JSON-able per-episode row (no tensors): the fields above (boxes xyxy satellite
        pixels) but ``decisions`` (and ``decodes`` when empty), plus ``final_box``,
        ``num_views``, ``actions`` and, with ground truth, ``final_iou``."""
        row = {k: v for k, v in dataclasses.asdict(self).items()
               if k != "decisions" and not (k == "decodes" and not v)}
        row["final_box"] = self.final_box
        row["num_views"] = self.num_views
        row["actions"] = [d.action for d in self.decisions]
        if self.ious:
            row["final_iou"] = self.final_iou
        return row


def new_record(spec: EpisodeSpec) -> EpisodeRecord:
    gt = None if spec.gt_box is None else [float(v) for v in spec.gt_box]
    return EpisodeRecord(spec.episode, spec.scene, target=spec.target, gt_box=gt)
