"""The localizer: MoPT single-view base + ActiveMoPT multi-view query update (SPEC §5).

Shapes: B batch, N UAV tokens, Ns satellite tokens (row-major over ``sat_grid``), P prompt
tokens, Nq object queries, d model width.  Boxes are normalized cxcywh on the satellite.

Flow per episode: ``P = encode_prompt(prompt)``; ``Q_1 = Attn_init(P, F_UAV1)``;
``Q_t = Attn_mv(Q_{t-1}, F_UAVt)``; ``decode(Q_t)``: the query tokens attend to the
satellite tokens (``Attn_sat``), a pooled query scores every satellite cell (``sat_attn``,
the target-centre auxiliary's logits), and a DETR-style decoder with ``Nq`` object queries
reads the satellite memory (tokens plus that heat map) and the query tokens.  Each object
query's centre is a soft-argmax over satellite cells refined by an offset, so boxes start
on the grid instead of at random.

Every satellite-side projection runs on the un-expanded satellite tokens: a batch of
candidates that share a satellite may pass ``sat_tokens`` with batch 1.

Explicit re-identification (ours, with the ``dual`` image encoder, ``reid_dim`` = e > 0):
image tokens carry the frozen view-robust embeddings as e extra channels, ``(.., d + e)``.
A grounding head points at the prompted target's cell in the first view (trained by
cross-entropy in stage 0); the embedding there is the target's.  Q then carries one more
token, the *target slot* (its first e channels: the sum of the target's unit embeddings
found so far).  Each later view is searched for it (cosine / ``REID_TAU``): that heat map
biases Attn_mv's attention, and the best match's embedding is added to the slot.  The
satellite cells are scored against the slot the same way and the scores join ``sat_attn``,
so every view votes for the target's satellite cell.  Q is ``(B, P + 1, d)`` then; the
engine and trainers never look inside Q.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from activegeo.models.backbones import PretrainedEncoder, build_image_encoder, build_text_encoder
from activegeo.models.blocks import (
    REID_TAU,
    CrossBlock,
    DecoderLayer,
    masked_mean,
    select_rows,
    top_box,
    weights_sha256,
)
from activegeo.models.prompt_encoder import PromptBatch, PromptEncoder
from activegeo.models.track_head import TrackHead

# the gate's two numbers are scaled so that stage 1's small learning rate (Adam moves a number by
# about lr a step) can open it fully within a schedule of a few thousand steps
MV_GATE_SCALE = 10.0


class Localizer(nn.Module):
    """MoPT / ActiveMoPT localizer; see the module docstring and docs/interfaces.md."""

    def __init__(
        self,
        uav_encoder: nn.Module,
        sat_encoder: nn.Module,
        prompt_encoder: PromptEncoder,
        *,
        d: int,
        heads: int,
        ffn: int,
        num_queries: int,
        decoder_layers: int,
        sat_grid: tuple[int, int],
        view_grid: tuple[int, int] | None = None,
        reuse_init_for_mv: bool = False,
        reid_dim: int = 0,
    ):
        super().__init__()
        self.uav_encoder, self.sat_encoder, self.prompt_encoder = uav_encoder, sat_encoder, prompt_encoder
        self.d, self.num_queries, self.sat_grid = d, num_queries, tuple(sat_grid)
        self.view_grid = None if view_grid is None else tuple(view_grid)  # (rows, cols) of a view's tokens
        self.reuse_init_for_mv = reuse_init_for_mv
        self.reid_dim = reid_dim
        if reid_dim:
            if reid_dim > d:
                raise ValueError(f"reid_dim={reid_dim} must not exceed d={d} (the target slot is a d-token)")
            self.ground_q, self.ground_k = nn.Linear(d, d), nn.Linear(d, d)
            # how much the re-identification scores weigh in Attn_mv and on the satellite
            self.reid_view_weight = nn.Parameter(torch.tensor(1.0))
            self.reid_sat_weight = nn.Parameter(torch.tensor(1.0))
        self.attn_init = CrossBlock(d, heads, ffn)
        self.attn_mv = CrossBlock(d, heads, ffn)
        self.mv_gate = None  # stage 1 may add it: enable_mv_gate
        self.track_head = None  # a later stage may add it: enable_track_head
        self.answer_overlap: float | None = None  # None: the latest decode answers; see set_answer_overlap
        self.attn_sat = CrossBlock(d, heads, ffn)
        self.heat_q, self.heat_s = nn.Linear(d, d), nn.Linear(d, d)
        self.query_embed = nn.Parameter(torch.randn(num_queries, d) * 0.1)
        self.decoder = nn.ModuleList(DecoderLayer(d, heads, ffn) for _ in range(decoder_layers))
        self.class_head = nn.Linear(d, 1)
        self.ref_q, self.ref_s = nn.Linear(d, d), nn.Linear(d, d)
        self.box_head = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 4))
        nn.init.zeros_(self.box_head[-1].weight)
        with torch.no_grad():  # start as centred boxes of ~8% of the image side
            self.box_head[-1].bias.copy_(torch.tensor([0.0, 0.0, -2.4, -2.4]))
        gh, gw = self.sat_grid
        ys, xs = torch.meshgrid((torch.arange(gh) + 0.5) / gh, (torch.arange(gw) + 0.5) / gw, indexing="ij")
        self.register_buffer("cell_centres", torch.stack([xs, ys], -1).view(-1, 2), persistent=False)

    def enable_mv_gate(self) -> None:
        """Gate every later view's update (ours): ``Q_t = Q_{t-1} + a_q (Attn_mv(Q_{t-1}, F_t) -
        Q_{t-1})`` and the target slot's ``+ a_s * found``, ``a = tanh(MV_GATE_SCALE * g)`` with
        ``g = 0`` at first, so a localizer just given its gate answers every number of views
        exactly as with one; stage 1 opens it only as far as later views help its loss."""
        if self.mv_gate is None:
            self.mv_gate = nn.Parameter(torch.zeros(2))
            if hasattr(self, "config"):
                self.config = {**self.config, "mv_gate": True}

    def enable_track_head(self, band_scale: float, hidden: int = 32) -> TrackHead:
        """Give the localizer a :class:`~activegeo.models.track_head.TrackHead` over its view
        grid (ours; ``activegeo train track-head`` trains it on a frozen localizer); the view
        tracks read later views through it.  Returns the head."""
        if self.track_head is None:
            self.track_head = TrackHead(self.view_grid, band_scale, hidden)
            if hasattr(self, "config"):
                self.config = {**self.config, "track_head": self.track_head.settings()}
        return self.track_head

    def set_answer_overlap(self, overlap: float | None) -> None:
        """How an episode's answer after several views is formed (ours; the episode engine reads
        it): None = the latest decode (the paper's); a number in (0, 1] = the mean of the latest
        decode and every earlier decode of the episode that overlaps it by IoU >= ``overlap``
        (:func:`activegeo.geometry.boxes.same_object_mean`).  Kept in the config, so the
        checkpoint's every user answers alike; it changes no weight."""
        if overlap is not None and not 0.0 < overlap <= 1.0:
            raise ValueError(f"the answer's overlap must lie in (0, 1], not {overlap}")
        self.answer_overlap = None if overlap is None else float(overlap)
        if hasattr(self, "config"):
            config = {k: v for k, v in self.config.items() if k != "answer_overlap"}
            self.config = config if overlap is None else {**config, "answer_overlap": self.answer_overlap}

    def gate_opening(self, i: int) -> torch.Tensor:
        """How far the gate lets a later view move the query (i = 0) or the target slot (1): 0..1."""
        return torch.tanh(MV_GATE_SCALE * self.mv_gate[i].float())

    # --- encoders --------------------------------------------------------------------
    def encode_views(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, U, U) float [0, 1] -> UAV tokens (B, N, d) with positional encoding."""
        return self.uav_encoder(images)

    def encode_satellite(self, images: torch.Tensor, reid_emb: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, S, S) float [0, 1] -> satellite tokens (B, Ns, d) with positional encoding.
        ``reid_emb`` (B, Ns, e): the dual encoder's frozen embeddings of ``images``, if known."""
        if reid_emb is not None:
            return self.sat_encoder(images, reid_emb=reid_emb)
        return self.sat_encoder(images)

    def encode_prompt(self, prompt: PromptBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """PromptBatch -> tokens (B, P, d), pad (B, P) True = padding."""
        return self.prompt_encoder(prompt)

    # --- re-identification helpers ----------------------------------------------------
    def _split(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Image tokens (.., d + e) -> (the d model channels, the e re-id channels or None)."""
        if not self.reid_dim:
            return tokens, None
        return tokens[..., : self.d], tokens[..., self.d:]

    def _slot(self, q: torch.Tensor, prompt_pad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Q -> (the prompt-query tokens (B, P, d), the unit target embedding (B, e) or None)."""
        p = prompt_pad.shape[1]
        if not self.reid_dim:
            return q, None
        return q[:, :p], F.normalize(q[:, p, : self.reid_dim].float(), dim=-1)

    def _with_slot(self, q: torch.Tensor, acc: torch.Tensor) -> torch.Tensor:
        slot = torch.zeros(q.shape[0], 1, self.d, dtype=q.dtype, device=q.device)
        slot[:, 0, : self.reid_dim] = acc.to(q.dtype)
        return torch.cat([q, slot], dim=1)

    def ground(self, prompt_tokens, prompt_pad, view_tokens) -> torch.Tensor:
        """Grounding logits (B, N): which cell of the prompt's own view shows the target."""
        pooled = self.ground_q(masked_mean(prompt_tokens, prompt_pad))
        return (self.ground_k(view_tokens) @ pooled[..., None])[..., 0] / math.sqrt(self.d)

    @staticmethod
    def _match(emb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Re-id logits: embeddings (B, N, e) against unit targets (B, e) -> (B, N)."""
        with torch.autocast(emb.device.type, enabled=False):
            return (emb.float() @ target.float()[..., None])[..., 0] / REID_TAU

    # --- query state -----------------------------------------------------------------
    def init_query(self, prompt_tokens, prompt_pad, view_tokens, need_grounding: bool = False):
        """Attn_init: prompt tokens (B, P, d) attend to the first view (B, N, d [+ e]) -> Q_1
        (B, P, d), or (B, P + 1, d) with the target slot (re-id).  With ``need_grounding``
        -> (Q_1, grounding logits (B, N) or None)."""
        view, emb = self._split(view_tokens)
        q = self.attn_init(prompt_tokens, view).masked_fill(prompt_pad[..., None], 0.0)
        logits = None
        if emb is not None:
            logits = self.ground(prompt_tokens, prompt_pad, view)
            pointer = torch.softmax(logits.float(), dim=-1)
            target = F.normalize((pointer[:, None, :] @ emb.float())[:, 0], dim=-1)  # (B, e)
            q = self._with_slot(q, target)
        return (q, logits) if need_grounding else q

    def reid_logits(self, q, prompt_pad, view_tokens) -> torch.Tensor | None:
        """The target slot of Q (B, P + 1, d) matched against a view's cells (B, N, d + e) ->
        re-id logits (B, N) float32, the match ``update_query`` reads that view with (before
        its band); None for a localizer without re-identification."""
        emb = self._split(view_tokens)[1]
        target = self._slot(q, prompt_pad)[1]
        return None if emb is None else self._match(emb, target)

    def update_query(self, q, prompt_pad, view_tokens, need_weights: bool = False, view_log_prior=None):
        """Attn_mv (Attn_init in the reuse ablation): Q_{t-1} + view (B, N, d [+ e]) -> Q_t.

        With re-id, the view is first searched for the target slot's embedding; the log of
        that match biases Attn_mv, and the matched embedding joins the slot.  With
        ``need_weights`` -> (Q_t, view_attn (B, N)): the attention over the view's cells,
        averaged over heads and the real prompt tokens (where the model looks for the target).

        ``view_log_prior`` (B, N): log-weights over the view's cells from outside the model (the
        epipolar band of the first prompt, :meth:`PosePrior.view_log_prior`), added to the
        re-id match (or, without re-id, to Attn_mv's attention logits)."""
        block = self.attn_init if self.reuse_init_for_mv else self.attn_mv
        view, emb = self._split(view_tokens)
        qp, target = self._slot(q, prompt_pad)
        bias = view_log_prior
        if emb is not None:
            logits = self._match(emb, target)
            if view_log_prior is not None:
                logits = logits + view_log_prior.float()
            match = torch.log_softmax(logits, dim=-1)  # (B, N)
            bias = self.reid_view_weight * match
            found = F.normalize((match.exp()[:, None, :] @ emb.float())[:, 0], dim=-1)
            if self.mv_gate is not None:
                found = self.gate_opening(1) * found
            acc = q[:, prompt_pad.shape[1], : self.reid_dim].float() + found
        out = block(qp, view, need_weights=need_weights, bias=bias)
        q_new, weights = out if need_weights else (out, None)
        if self.mv_gate is not None:
            q_new = qp + self.gate_opening(0).to(q_new.dtype) * (q_new - qp)
        q_new = q_new.masked_fill(prompt_pad[..., None], 0.0)
        if emb is not None:
            q_new = self._with_slot(q_new, acc)
        if not need_weights:
            return q_new
        keep = (~prompt_pad).to(weights.dtype)[..., None]  # (B, P, 1)
        view_attn = (weights * keep).sum(1) / keep.sum(1).clamp(min=1.0)
        return q_new, view_attn

    # --- prediction ------------------------------------------------------------------
    def decode(self, q, prompt_pad, sat_tokens, sat_index=None, sat_log_prior=None) -> dict:
        """Q (B, P, d), pad (B, P), satellite tokens (B or 1, Ns, d) ->
        ``pred_logits`` (B, Nq) objectness logits, ``pred_boxes`` (B, Nq, 4) normalized
        cxcywh, ``sat_attn`` (B, Ns) target-cell logits.

        ``sat_log_prior`` (B, Ns): log-weights over satellite cells from outside the query
        (e.g. another view's map, ``benchmarks/fusion_ceiling.py``); the target-cell map is
        then ``log_softmax(sat_attn) + sat_log_prior``.  All zeros change no box.

        With ``sat_index`` (B,) long, ``sat_tokens`` (S, Ns, d) holds S distinct satellites
        and row b reads satellite ``sat_index[b]``: every satellite-side projection then runs
        once per satellite, not once per row (episodes of one scene share it)."""
        b, scale = q.shape[0], 1.0 / math.sqrt(self.d)
        q, target = self._slot(q, prompt_pad)
        sat_tokens, sat_emb = self._split(sat_tokens)
        qs = self.attn_sat(q, sat_tokens, kv_index=sat_index).masked_fill(prompt_pad[..., None], 0.0)
        pooled = self.heat_q(masked_mean(qs, prompt_pad))
        # matmul broadcasts a batch-1 satellite over the queries' batch
        sat_attn = (select_rows(self.heat_s(sat_tokens), sat_index) @ pooled[..., None])[..., 0] * scale
        if target is not None:  # every view found so far votes for the target's satellite cell
            # a batch-1 satellite broadcasts in the matmul like the learned scores above
            match = self._match(select_rows(sat_emb, sat_index), target)
            sat_attn = sat_attn + self.reid_sat_weight * torch.log_softmax(match, dim=-1)
        if sat_log_prior is not None:
            sat_attn = torch.log_softmax(sat_attn.float(), dim=-1) + sat_log_prior.float()
        heat = torch.log1p(torch.softmax(sat_attn, dim=1) * sat_attn.shape[1])
        h = self.query_embed.expand(b, -1, -1)
        for layer in self.decoder:
            h = layer(h, qs, prompt_pad, sat_tokens, heat, sat_index)
        with torch.autocast(h.device.type, enabled=False):  # boxes and scores in fp32 under any autocast
            return self._boxes(h.float(), sat_tokens.float(), sat_attn.float(), sat_index, scale)

    def _boxes(self, h, sat_tokens, sat_attn, sat_index, scale) -> dict:
        """Object queries h (B, Nq, d) -> the ``decode`` outputs (see there)."""
        ref_logits = self.ref_q(h) @ select_rows(self.ref_s(sat_tokens), sat_index).transpose(1, 2) * scale
        ref = torch.softmax(ref_logits + sat_attn[:, None, :], dim=-1) @ self.cell_centres
        delta = self.box_head(h)
        centre = torch.sigmoid(torch.logit(ref.clamp(1e-4, 1 - 1e-4)) + delta[..., :2])
        boxes = torch.cat([centre, torch.sigmoid(delta[..., 2:])], dim=-1)
        # objectness = a learned logit + the target heat map's log-probability at the box
        # centre: the score is grounded in the same map the centre auxiliary trains, so the
        # top query is the one sitting on the likeliest cell (a free class head alone stayed
        # near chance in the demo: top-query IoU 0.10 while the best query reached 0.53)
        heat_at_box = torch.log_softmax(sat_attn, dim=1).gather(1, self._cell_index(centre))
        logits = self.class_head(h)[..., 0] + heat_at_box
        return {"pred_logits": logits, "pred_boxes": boxes, "sat_attn": sat_attn}

    def _cell_index(self, centre: torch.Tensor) -> torch.Tensor:
        """(B, Nq, 2) normalized xy -> (B, Nq) row-major index of the satellite cell holding it."""
        gh, gw = self.sat_grid
        col = (centre[..., 0] * gw).floor().clamp(0, gw - 1).long()
        row = (centre[..., 1] * gh).floor().clamp(0, gh - 1).long()
        return row * gw + col

    def forward(self, sat_tokens, view_tokens, view_mask, prompt: PromptBatch,
                first_and_last_only: bool = False, view_attn: bool = False,
                sat_log_prior=None, view_log_prior=None) -> list[dict]:
        """Satellite tokens (B, Ns, d), view tokens (B, T, N, d), view_mask (B, T) True = real
        (step 0 must be real, real steps a prefix), prompt -> list over t of ``decode``
        outputs, each also holding ``query`` Q_t (B, P, d) and ``prompt_pad`` (B, P).  A
        padded step keeps Q of the step before, so its output repeats the last real one.

        ``first_and_last_only`` decodes just Q_1 and each sample's last real Q (a list of 2,
        as if T were 2 with both steps real): what first + final supervision needs, and the
        decoder is most of a training step's cost.

        ``view_attn``: the last output also holds ``view_attn`` (B, T, N), Attn_mv's attention
        over each later view's cells (:meth:`update_query`; step 0 is zeros).  With re-id the
        first output also holds ``grounding`` (B, N), the grounding head's logits.

        ``sat_log_prior`` (B, Ns) joins every decode, ``view_log_prior`` (B, T, N) step t's
        update (``decode``, ``update_query``): the pose prior and epipolar bands."""
        tokens, pad = self.encode_prompt(prompt)
        q, grounding = self.init_query(tokens, pad, view_tokens[:, 0], need_grounding=True)

        def decode(q):
            return {**self.decode(q, pad, sat_tokens, sat_log_prior=sat_log_prior), "query": q, "prompt_pad": pad}

        outs = [decode(q)]
        if grounding is not None:
            outs[0]["grounding"] = grounding
        attn = [torch.zeros(view_tokens.shape[:3:2], device=q.device)] if view_attn else None
        for t in range(1, view_tokens.shape[1]):
            band = None if view_log_prior is None else view_log_prior[:, t]
            q_new = self.update_query(q, pad, view_tokens[:, t], need_weights=view_attn, view_log_prior=band)
            if view_attn:
                q_new, a = q_new
                attn.append(a.float())
            q = torch.where(view_mask[:, t, None, None], q_new, q)
            if not first_and_last_only:
                outs.append(decode(q))
        if first_and_last_only:
            outs.append(decode(q))
        if view_attn:
            outs[-1]["view_attn"] = torch.stack(attn, dim=1)
        return outs

    @property
    def state_dim(self) -> int:
        return self.d + (7 if self.reid_dim else 5)

    def state_embedding(self, q, prompt_pad, out) -> torch.Tensor:
        """Policy input (B, state_dim), detached: pooled Q (d) + top box cxcywh (4) + its score
        (1); with re-id also the top satellite cell's probability and the target slot's norm
        (how much the views found so far agree)."""
        boxes, scores = top_box(out)
        qp, _ = self._slot(q, prompt_pad)
        parts = [masked_mean(qp, prompt_pad), boxes, scores[:, None]]
        if self.reid_dim:
            parts += [torch.softmax(out["sat_attn"].float(), dim=1).amax(1, keepdim=True),
                      q[:, prompt_pad.shape[1], : self.reid_dim].float().norm(dim=1, keepdim=True)]
        return torch.cat([p.float() for p in parts], dim=1).detach()

    # --- training helpers ------------------------------------------------------------
    def frozen_in_multiview(self) -> list[nn.Module]:
        """Modules frozen in stage 1: the encoders (image and prompt), Attn_init and the
        grounding head (with re-id)."""
        grounding = [self.ground_q, self.ground_k] if self.reid_dim else []
        return [self.uav_encoder, self.sat_encoder, self.prompt_encoder, self.attn_init, *grounding]

    def pretrained_backbones(self) -> dict[str, PretrainedEncoder]:
        """The encoders around a backbone loaded from a local folder (DINOv2, CLIP text), by
        attribute path: ``.model`` the backbone, ``.source`` its folder, ``.frozen``."""
        return {name: m for name, m in self.named_modules(remove_duplicate=False) if isinstance(m, PretrainedEncoder)}

    def frozen_modules(self) -> dict[str, nn.Module]:
        """Submodules that never train, by attribute path: the pretrained backbones loaded
        frozen (``freeze_pretrained``) and every module marked ``always_frozen`` (the
        view-robust encoder's body); one instance shared by the UAV and satellite sides is
        listed under both names.  The trainer keeps them out of the optimizer in every stage;
        checkpoints reference the pretrained ones by folder + sha256 instead of storing them."""
        frozen = {f"{name}.model": m.model for name, m in self.pretrained_backbones().items() if m.frozen}
        frozen |= {name: m for name, m in self.named_modules(remove_duplicate=False)
                   if getattr(m, "always_frozen", False)}
        return frozen

    def encoder_hash(self) -> str:
        """sha256 over the image encoders' weights: the feature cache key."""
        return weights_sha256({f"{prefix}.{name}": t for prefix, module in
                               (("uav", self.uav_encoder), ("sat", self.sat_encoder))
                               for name, t in module.state_dict().items()})


DEFAULTS: dict = {
    "architecture": "mopt",
    "d": 64,
    "heads": 4,
    "ffn": 128,
    "num_queries": 16,
    "decoder_layers": 2,
    "uav_px": 64,
    "sat_px": 128,
    "image_backbone": "cnn",
    "text_backbone": "words",
    "vocab_size": 2,
    "text_layers": 1,
    "max_text_len": 32,
    "fourier_freqs": 8,
    "cnn_widths": [16, 32, 48],
    "cnn_extra_blocks": 1,
    "reid_dim": 64,
    "reid_widths": [48, 96, 128],
    "reid_extra_blocks": 2,
    "reid_encoder": None,
    "dinov2_path": None,
    "clip_path": None,
    "freeze_pretrained": True,
    "reuse_init_for_mv": False,
}


def build_localizer(**numbers) -> Localizer:
    """Build a :class:`Localizer` from plain numbers (see :data:`DEFAULTS`); the resolved
    numbers are kept as ``loc.config`` so a checkpoint can rebuild the same model.

    ``mv_gate=True`` (not a default: stage 1 adds the gate, :meth:`Localizer.enable_mv_gate`)
    rebuilds a gated model; the configs of ungated ones do not mention it.  ``track_head``
    (``{"band_scale", "hidden"}``, :meth:`Localizer.enable_track_head`) and ``answer_overlap``
    (:meth:`Localizer.set_answer_overlap`) likewise."""
    numbers = dict(numbers)
    mv_gate = bool(numbers.pop("mv_gate", False))
    track_head = numbers.pop("track_head", None)
    answer_overlap = numbers.pop("answer_overlap", None)
    unknown = set(numbers) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown localizer settings: {sorted(unknown)}")
    cfg = {**DEFAULTS, **numbers}
    if cfg["architecture"] != "mopt":
        raise TypeError(f"build_localizer builds architecture 'mopt', not {cfg['architecture']!r}")
    cfg["cnn_widths"], cfg["reid_widths"] = list(cfg["cnn_widths"]), list(cfg["reid_widths"])
    d = cfg["d"]
    kw = {k: cfg[k] for k in ("cnn_widths", "cnn_extra_blocks", "reid_dim", "reid_widths",
                              "reid_extra_blocks", "dinov2_path", "clip_path",
                              "freeze_pretrained", "vocab_size", "text_layers", "heads", "max_text_len")}
    uav = build_image_encoder(cfg["image_backbone"], d, **kw)
    sat = build_image_encoder(cfg["image_backbone"], d, share=uav, **kw)  # one frozen backbone
    prompt = PromptEncoder(d, build_text_encoder(cfg["text_backbone"], d, **kw), cfg["fourier_freqs"])
    loc = Localizer(uav, sat, prompt, d=d, heads=cfg["heads"], ffn=cfg["ffn"],
                    num_queries=cfg["num_queries"], decoder_layers=cfg["decoder_layers"],
                    sat_grid=sat.grid(cfg["sat_px"]), view_grid=uav.grid(cfg["uav_px"]),
                    reuse_init_for_mv=cfg["reuse_init_for_mv"],
                    reid_dim=cfg["reid_dim"] if cfg["image_backbone"] == "dual" else 0)
    loc.config = cfg
    if mv_gate:
        loc.enable_mv_gate()
    if track_head is not None:
        loc.enable_track_head(**track_head)
    if answer_overlap is not None:
        loc.set_answer_overlap(answer_overlap)
    return loc
