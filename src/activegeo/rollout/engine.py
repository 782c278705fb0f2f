"""THE episode engine: one loop over episode steps for the oracle, GRPO rollouts,
evaluation, the Gym env and the agent.

An episode starts with Q = Attn_init(prompt, initial view) and a decoded box; then, while it
is live, the policy sees a :class:`StepContext` and answers 0 (Stop) or a viewpoint id;
Continue runs Attn_mv with that view's cached tokens and decodes again.  At most
``max_obs = 7`` observations, the initial one included: a decision after each of the first
6, none after the 7th (stop reason ``"limit"``); an episode with no unseen available view
left ends without a decision (``"no_views_left"``).  A batch of episodes steps together and
only live rows are computed, so ``batch_size=1`` is the one-episode-at-a-time mode on the
same code path.

What a policy may see: the detached state embedding, the observed and available masks, the
step index, the current boxes, and its own bookkeeping (episode ids, views taken).  Ground
truth and the ``lookahead`` of candidate views live in :class:`Privileged`, handed only to
policies that declare ``privileged = True`` (the oracle, a reference, never a method).

Boxes in records and contexts are xyxy **satellite pixels**; IoU and the centre distance rho
(normalized by the satellite diagonal) come from :mod:`activegeo.geometry.boxes`.  The box
after an observation is the episode's answer had it stopped there: the latest decode, or, for a
localizer with an ``answer_overlap`` (ours, ``Localizer.set_answer_overlap``), the mean of the
episode's decodes on the same object as the latest; the oracle's look-ahead, the records' IoUs
(the rewards) and what a policy sees all use that answer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from activegeo.geometry import boxes as bx
from activegeo.geometry.pose_prior import ViewTracks
from activegeo.models.blocks import top_box
from activegeo.rollout.records import (
    MAX_OBSERVATIONS,
    STOP,
    Decision,
    DecisionRecord,
    EpisodeRecord,
    EpisodeSpec,
    Policy,
    Privileged,
    StepContext,
    as_decision,
    new_record,
)
from activegeo.utils.precision import autocast, to_fp32

__all__ = ["MAX_OBSERVATIONS", "STOP", "Decision", "DecisionRecord", "EpisodeBatch", "EpisodeRecord", "EpisodeSpec",
           "Policy", "Privileged", "StepContext", "pad_prompt", "prior_rows", "run_episodes"]


class EpisodeBatch:
    """Live state of a batch of B episodes (rows), stepped together.

    ``prompt_tokens`` (B, P, d) and ``prompt_pad`` (B, P) come from ``loc.encode_prompt``;
    ``cache.get(scene)`` gives the frozen features.  Everything runs under ``no_grad``: the
    localizer is frozen whenever the engine runs.  ``sat_log_prior`` (B, Ns): log-weights over
    satellite cells from outside the localizer (e.g. :class:`~activegeo.geometry.pose_prior.PosePrior`
    of the prompt), added to every decode of the row's map (``Localizer.decode``).
    ``view_log_prior`` (B, M, N): log-weights over the cells of each of the M views (the
    prompt's epipolar bands, ``PosePrior.view_log_prior``), added to the re-id match of every
    later view the row reads (``Localizer.update_query``).  ``view_tracks``
    (:class:`~activegeo.geometry.pose_prior.ViewTracks`, with ``sat_log_prior``): every later
    view the row reads adds its re-id match's ground tracks to the row's satellite prior, for
    that decode and every one after (ours).
    """

    def __init__(
        self,
        localizer,
        cache,
        episodes: Sequence[EpisodeSpec],
        prompt_tokens: torch.Tensor,
        prompt_pad: torch.Tensor,
        sat_px: int,
        max_obs: int = MAX_OBSERVATIONS,
        lookahead_chunk: int = 2048,
        precision: str = "fp32",
        sat_log_prior: torch.Tensor | None = None,
        view_log_prior: torch.Tensor | None = None,
        view_tracks: ViewTracks | None = None,
    ):
        if view_tracks is not None and sat_log_prior is None:
            raise ValueError("view tracks join the satellite prior: they need a sat_log_prior")
        self.loc, self.cache = localizer, cache
        self.tracks = view_tracks
        self.overlap = getattr(localizer, "answer_overlap", None)
        self.precision = precision
        self.episodes = list(episodes)
        self.sat_px = sat_px
        self.max_obs = max_obs
        self.lookahead_chunk = lookahead_chunk
        self.diag = sat_px * math.sqrt(2.0)
        self._scenes: tuple[str, ...] = ()
        self._index_scenes()
        dev = self.sat.device
        B, M = len(self.episodes), self.available.shape[1]
        self.num_views = M
        self.pad = prompt_pad.to(dev)
        # copies: restart() writes rows of them, never the caller's tensors
        self.prior = None if sat_log_prior is None else sat_log_prior.to(dev, torch.float32, copy=True)
        self.band = None if view_log_prior is None else view_log_prior.to(dev, torch.float32, copy=True)
        self.observed = torch.zeros(B, M, dtype=torch.bool, device=dev)
        self.n_obs = torch.zeros(B, dtype=torch.long, device=dev)
        self.live = torch.ones(B, dtype=torch.bool, device=dev)
        self.has_gt = all(e.gt_box is not None for e in self.episodes)
        self.gt = (
            torch.tensor([e.gt_box for e in self.episodes], dtype=torch.float64, device=dev)
            if self.has_gt
            else None
        )
        self.records = [new_record(e) for e in self.episodes]
        init = self._initial_views(self.episodes)
        rows = torch.arange(B, device=dev)
        with torch.no_grad(), self._amp():
            self.Q = localizer.init_query(prompt_tokens.to(dev), self.pad, self._view_tokens(rows, init)).float()
            self.state = torch.empty(0)
            self.boxes = torch.zeros(B, 4, dtype=torch.float64, device=dev)
            # (B, max_obs, 4) every row's decodes so far, kept only for the same-object mean
            self.decodes = (None if self.overlap is None
                            else torch.zeros(B, max_obs, 4, dtype=torch.float64, device=dev))
            self.scores = torch.zeros(B, device=dev)
            self._decode(rows, init, first=True)

    def restart(self, rows: torch.Tensor, episodes: Sequence[EpisodeSpec], prompt_tokens: torch.Tensor,
                prompt_pad: torch.Tensor, sat_log_prior: torch.Tensor | None = None,
                view_log_prior: torch.Tensor | None = None) -> None:
        """Start new ``episodes`` in ``rows`` (R,) long, e.g. finished ones (a vector env's
        reset): their history, query and record start over; the other rows are untouched.

        ``prompt_tokens`` (R, P', d), ``prompt_pad`` (R, P') from ``loc.encode_prompt``; a
        width P' that differs from the batch's is padded (padding tokens change nothing).
        ``sat_log_prior`` (R, Ns), ``view_log_prior`` (R, M, N): the new rows' priors, for a
        batch made with them."""
        if len(rows) == 0:
            return
        episodes = list(episodes)
        if self.has_gt and any(e.gt_box is None for e in episodes):
            raise ValueError("this batch has ground truth: restarted episodes need gt_box too")
        if (sat_log_prior is None) != (self.prior is None):
            raise ValueError("restarted episodes need a sat_log_prior exactly when the batch has one")
        if (view_log_prior is None) != (self.band is None):
            raise ValueError("restarted episodes need a view_log_prior exactly when the batch has one")
        init = self._initial_views(episodes)
        for r, e in zip(rows.tolist(), episodes, strict=True):
            self.episodes[r] = e
            self.records[r] = new_record(e)
        self._index_scenes()
        dev = self.sat.device
        rows, init = rows.to(dev), init.to(dev)
        tokens, pad = prompt_tokens.to(dev), prompt_pad.to(dev)
        width = max(pad.shape[1], self.pad.shape[1])
        self.Q, self.pad = pad_prompt(self.Q, self.pad, width)
        tokens, pad = pad_prompt(tokens, pad, width)
        if self.has_gt:
            self.gt[rows] = torch.tensor([e.gt_box for e in episodes], dtype=torch.float64, device=dev)
        self.observed[rows] = False
        self.n_obs[rows] = 0
        self.live[rows] = True
        self.pad[rows] = pad
        if self.prior is not None:
            self.prior[rows] = sat_log_prior.float().to(dev)
        if self.band is not None:
            self.band[rows] = view_log_prior.float().to(dev)
        with torch.no_grad(), self._amp():
            self.Q[rows] = self.loc.init_query(tokens, pad, self._view_tokens(rows, init)).float()
            self._decode(rows, init)

    # --- internals -----------------------------------------------------------------------
    def _amp(self):
        """The localizer's forward in the engine's precision; what leaves it is cast to fp32."""
        return autocast(self.precision, self.sat.device)

    def _index_scenes(self) -> None:
        """(Re)build the satellite tokens (S, Ns, d) and view tokens of the episodes' distinct
        scenes, the row -> scene index (B,) and the availability masks (B, M)."""
        scenes = tuple(sorted({e.scene for e in self.episodes}))
        if scenes != self._scenes:
            feats = [self.cache.get(s) for s in scenes]
            self.sat = torch.stack([f.sat for f in feats])  # (S, Ns, d)
            self.views = [f.views for f in feats]  # S x (M, N, d)
            self._scene_available = torch.stack([f.available.bool() for f in feats]).to(self.sat.device)
            self._scenes = scenes
        index = {s: i for i, s in enumerate(scenes)}
        self.scene_idx = torch.tensor([index[e.scene] for e in self.episodes], dtype=torch.long,
                                      device=self.sat.device)
        self.available = self._scene_available[self.scene_idx]

    def _initial_views(self, episodes: Sequence[EpisodeSpec]) -> torch.Tensor:
        """(R,) long initial view ids; ValueError for one outside 1..M."""
        m = self._scene_available.shape[1]
        for e in episodes:
            if not 1 <= e.initial_view <= m:
                raise ValueError(f"episode {e.episode}: initial view {e.initial_view} outside 1..{m}")
        return torch.tensor([e.initial_view for e in episodes], dtype=torch.long, device=self.sat.device)

    def _view_tokens(self, rows: torch.Tensor, view_ids: torch.Tensor) -> torch.Tensor:
        """(R,) rows, (R,) view ids -> (R, N, d) cached tokens of those views."""
        return torch.stack(
            [self.views[s][v - 1] for s, v in zip(self.scene_idx[rows].tolist(), view_ids.tolist(), strict=True)]
        )

    def _prior(self, rows: torch.Tensor) -> dict:
        """``decode``'s prior argument for ``rows``; none without a prior (the passive
        baselines' decoders take no prior)."""
        return {} if self.prior is None else {"sat_log_prior": self.prior[rows]}

    def _read_view(self, rows: torch.Tensor, view_ids: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Reading views ``view_ids`` (R,) in ``rows`` (R,) -> (their Q after it, ``decode``'s
        prior argument after it): the rows' bands join the re-id match if any, and with view
        tracks the view's match, from the target slot before it, joins the satellite prior."""
        tokens = self._view_tokens(rows, view_ids)
        band = None if self.band is None else self.band[rows, view_ids - 1]
        prior = self._prior(rows)
        if self.tracks is not None and (logits := self.loc.reid_logits(self.Q[rows], self.pad[rows], tokens)) is not None:
            prior = {"sat_log_prior": prior["sat_log_prior"] + self.tracks.log_prior(view_ids, logits, band)}
        # without bands the call is the plain one (localizers without the argument still work)
        q = self.loc.update_query(self.Q[rows], self.pad[rows], tokens,
                                  **({} if band is None else {"view_log_prior": band}))
        return q, prior

    def _boxes_px(self, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        box, score = top_box(out)
        xyxy = bx.denormalize(bx.cxcywh_to_xyxy(box.double()), self.sat_px, self.sat_px)
        return xyxy, score

    def _answer(self, rows: torch.Tensor, decoded: torch.Tensor) -> torch.Tensor:
        """The answer (R, 4) xyxy pixels of ``rows`` (R,) whose next decode is ``decoded``
        (R, 4): that decode, or with an ``answer_overlap`` its mean with the rows' earlier
        decodes on the same object."""
        if self.overlap is None:
            return decoded
        earlier = torch.arange(self.max_obs, device=rows.device) < self.n_obs[rows, None]
        return bx.same_object_mean(self.decodes[rows], decoded, self.overlap, earlier)

    def _decode(self, rows: torch.Tensor, view_ids: torch.Tensor, first: bool = False) -> None:
        with self._amp():
            out = to_fp32(self.loc.decode(self.Q[rows], self.pad[rows], self.sat, sat_index=self.scene_idx[rows],
                                          **self._prior(rows)))
        decoded, score = self._boxes_px(out)
        xyxy = self._answer(rows, decoded)
        if self.overlap is not None:
            self.decodes[rows, self.n_obs[rows]] = decoded
        state = self.loc.state_embedding(self.Q[rows], self.pad[rows], out).detach()
        if first:
            self.state = torch.zeros(len(self.episodes), state.shape[1], dtype=state.dtype, device=state.device)
        self.state[rows] = state
        self.boxes[rows] = xyxy
        self.scores[rows] = score.to(self.scores.dtype)
        self.observed[rows, view_ids - 1] = True
        self.n_obs[rows] += 1
        if self.has_gt:
            u = bx.iou(xyxy, self.gt[rows])
            rho = bx.centre_distance(xyxy, self.gt[rows]) / self.diag
        boxes, scores, views = xyxy.tolist(), score.tolist(), view_ids.tolist()
        own = None if self.overlap is None else decoded.tolist()
        if self.has_gt:
            ious, rhos = u.tolist(), rho.tolist()
        for j, r in enumerate(rows.tolist()):  # python lists: one conversion, not one per number
            rec = self.records[r]
            rec.views.append(int(views[j]))
            rec.boxes.append(boxes[j])
            if own is not None:
                rec.decodes.append(own[j])
            rec.scores.append(float(scores[j]))
            if self.has_gt:
                rec.ious.append(ious[j])
                rec.rhos.append(rhos[j])

    def _lookahead(self, rows: torch.Tensor, candidates: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        result = torch.full(candidates.shape, float("nan"), dtype=torch.float64, device=candidates.device)
        pairs = valid.nonzero()
        scene = self.scene_idx[rows[pairs[:, 0]]]
        with torch.no_grad():
            # one scene per decode: its satellite tokens go in once (batch 1), half the cost
            for s in scene.unique().tolist():
                in_scene = pairs[scene == s]
                for lo in range(0, len(in_scene), self.lookahead_chunk):
                    p = in_scene[lo : lo + self.lookahead_chunk]
                    r = rows[p[:, 0]]
                    v = candidates[p[:, 0], p[:, 1]]
                    with self._amp():
                        q, prior = self._read_view(r, v)
                        out = to_fp32(self.loc.decode(q, self.pad[r], self.sat[s : s + 1], **prior))
                    decoded, _ = self._boxes_px(out)
                    result[p[:, 0], p[:, 1]] = bx.iou(self._answer(r, decoded), self.gt[r])
        return result

    # --- the step API ----------------------------------------------------------------------
    def observe(self, rows: torch.Tensor, view_ids: torch.Tensor) -> None:
        """Add view ``view_ids`` (R,) to the history of ``rows`` (R,) and decode."""
        if len(rows) == 0:
            return
        with torch.no_grad():
            with self._amp():
                q, prior = self._read_view(rows, view_ids)
            self.Q[rows] = q.float()
            if self.tracks is not None:
                self.prior[rows] = prior["sat_log_prior"].float()
            self._decode(rows, view_ids)

    def settle(self) -> torch.Tensor:
        """End live episodes that cannot decide (limit reached, nothing left to observe);
        return the rows (R,) long that await a decision."""
        selectable = (self.available & ~self.observed).any(1)
        for reason, ends in (("limit", self.n_obs >= self.max_obs), ("no_views_left", ~selectable)):
            for r in (self.live & ends).nonzero().flatten().tolist():
                self.records[r].stop_reason = reason
                self.live[r] = False
        return self.live.nonzero().flatten()

    def context(self, rows: torch.Tensor, privileged: bool = False) -> StepContext:
        ctx = StepContext(
            state=self.state[rows],
            observed=self.observed[rows],
            available=self.available[rows],
            step=self.n_obs[rows],
            boxes=self.boxes[rows],
            scores=self.scores[rows],
            episodes=[self.episodes[r] for r in rows.tolist()],
            history=[list(self.records[r].views) for r in rows.tolist()],
        )
        if privileged:
            if not self.has_gt:
                raise ValueError("a privileged policy needs ground-truth boxes for every episode")
            ctx.privileged = Privileged(
                gt_boxes=self.gt[rows],
                ious=bx.iou(self.boxes[rows], self.gt[rows]),
                lookahead=lambda cand, valid: self._lookahead(rows, cand, valid),
            )
        return ctx

    def apply(self, rows: torch.Tensor, decision: torch.Tensor | Decision) -> None:
        """Record the decisions for ``rows``; Stop ends an episode, a view id observes it."""
        decision = as_decision(decision)
        actions = decision.actions.to(rows.device).long()
        if actions.shape != rows.shape:
            raise ValueError(f"policy returned {tuple(actions.shape)} actions for {len(rows)} episodes")
        go = actions > STOP
        if (actions < 0).any() or (actions > self.num_views).any():
            raise ValueError("policy returned an action outside 0..M")
        selectable = self.available[rows] & ~self.observed[rows]
        if not selectable[go, actions[go] - 1].all():
            raise ValueError("policy chose an observed or unavailable viewpoint")
        # one device->host copy per field for the whole batch, not one per row
        states = self.state[rows].detach().cpu()
        observed, available = self.observed[rows].cpu(), self.available[rows].cpu()
        steps, acts = self.n_obs[rows].tolist(), actions.tolist()
        log_probs = [None] * len(acts) if decision.log_prob is None else decision.log_prob.tolist()
        gains = None if decision.view_gain is None else decision.view_gain.detach().float().cpu()
        for j, r in enumerate(rows.tolist()):
            self.records[r].decisions.append(
                DecisionRecord(step=steps[j], state=states[j].clone(), observed=observed[j].clone(),
                               available=available[j].clone(), action=acts[j], log_prob=log_probs[j],
                               view_gain=None if gains is None else gains[j].clone())
            )
        stops = rows[~go]
        self.live[stops] = False
        for r in stops.tolist():
            self.records[r].stop_reason = "policy"
        self.observe(rows[go], actions[go])

    def run(self, policy: Policy) -> list[EpisodeRecord]:
        """Step every episode to its end with ``policy``."""
        privileged = bool(getattr(policy, "privileged", False))
        while len(rows := self.settle()):
            with torch.no_grad():
                decision = policy.decide(self.context(rows, privileged))
            self.apply(rows, decision)
        return self.records


def pad_prompt(tokens: torch.Tensor, pad: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Prompt tokens (B, P, d) and pad (B, P) widened to ``width`` >= P with padding tokens
    (zeros, pad True), which no localizer step reads."""
    extra = width - pad.shape[1]
    if extra <= 0:
        return tokens, pad
    tokens = torch.cat([tokens, tokens.new_zeros(tokens.shape[0], extra, tokens.shape[2])], dim=1)
    return tokens, torch.cat([pad, pad.new_ones(pad.shape[0], extra)], dim=1)


def prior_rows(index, sat_log_prior: torch.Tensor | None = None,
               view_log_prior: torch.Tensor | None = None) -> dict[str, torch.Tensor | None]:
    """The engine's prior arguments for episodes ``index`` (indices, list or tensor) of
    per-episode priors (``sat_log_prior`` (E, Ns), ``view_log_prior`` (E, M, N), each or None)."""
    index = torch.as_tensor(index)
    return {"sat_log_prior": None if sat_log_prior is None else sat_log_prior[index],
            "view_log_prior": None if view_log_prior is None else view_log_prior[index]}


def run_episodes(
    localizer,
    cache,
    episodes: Sequence[EpisodeSpec],
    prompt,
    policy: Policy,
    sat_px: int,
    max_obs: int = MAX_OBSERVATIONS,
    batch_size: int = 256,
    precision: str = "fp32",
    sat_log_prior: torch.Tensor | None = None,
    view_log_prior: torch.Tensor | None = None,
    view_tracks: ViewTracks | None = None,
) -> list[EpisodeRecord]:
    """Run ``episodes`` (with ``prompt``, a PromptBatch with one row per episode; rows are
    taken with ``prompt.take``) to the end,
    ``batch_size`` at a time (1 = one episode at a time), and return their records in order.
    ``precision`` (resolved: fp32, bf16, fp16) is the localizer's forward precision;
    ``sat_log_prior`` (len(episodes), Ns), ``view_log_prior`` (len(episodes), M, N) or None,
    ``view_tracks``: see :class:`EpisodeBatch`."""
    records: list[EpisodeRecord] = []
    for lo in range(0, len(episodes), batch_size):
        idx = list(range(lo, min(lo + batch_size, len(episodes))))
        with torch.no_grad(), autocast(precision, next(localizer.parameters()).device):
            tokens, pad = localizer.encode_prompt(prompt.take(torch.as_tensor(idx)))
        batch = EpisodeBatch(localizer, cache, [episodes[i] for i in idx], tokens.float(), pad, sat_px,
                             max_obs, precision=precision, view_tracks=view_tracks,
                             **prior_rows(idx, sat_log_prior, view_log_prior))
        records.extend(batch.run(policy))
    return records
