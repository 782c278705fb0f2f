"""The action policy (SPEC §6): a stop head and a view head over M viewpoints.

Inputs, and nothing else: the detached localization state (``Localizer.state_embedding``,
(B, D_state)) and the observation history, a binary observed/unseen status per viewpoint
(B, M), plus the initial (prompted) viewpoint id (B,).  The history goes through a learned
embedding that can be switched off for the paper's ablation; the observed mask still masks
the view head either way.  Observed and unavailable viewpoints get -inf view logits; nothing
is masked by visibility.

The view frame: with ``view_frame="absolute"`` (SPEC §6) the history embedding and the view
head see viewpoint ids as they are.  With ``view_frame="initial"`` (ours) both see the grid
turned so that the initial view's azimuth is azimuth 0: slot ``(ring, d)`` is the viewpoint
of that ring ``d`` azimuth steps clockwise of the initial view.  A target's surroundings
come at any azimuth, so what a next view is worth depends on where it is seen from relative
to the first view (e.g. 90 degrees round versus straight across), not on its compass
bearing; in the initial frame what every episode teaches about "90 degrees round" lands in
one slot instead of in one of 18 viewpoint ids.  The logits come back per viewpoint id, so
actions are unchanged.

Actions are ``0 = Stop`` and ``v = 1..M`` = continue to viewpoint v.  The joint
log-probability of an action is ``log p_stop`` for Stop and
``log(1 - p_stop) + log pi_view(v)`` for Continue to v.  :meth:`ActionPolicy.evaluate` both
samples/picks actions and re-scores stored ones; rollouts, SFT, GRPO and evaluation all go
through it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from activegeo.models.checkpoint import (
    CONFIG,
    WEIGHTS,
    load_state_strict,
    read_checkpoint,
    save_checkpoint,
)
from activegeo.utils.errors import UserError

POLICY_KIND = "policy"


@dataclass(frozen=True)
class PolicyConfig:
    state_dim: int
    """D_state of the localizer's state embedding."""
    num_views: int = 54
    hidden: int = 256
    history_dim: int = 64
    layers: int = 2
    """Hidden layers of the shared trunk."""
    use_history: bool = True
    """False = the paper's "w/o observation-history embedding" ablation (mask still applies)."""
    view_frame: str = "absolute"
    """``absolute`` = viewpoint ids as they are (SPEC §6); ``initial`` = history and view head in
    the initial view's azimuth frame (ours; see the module docstring)."""
    azimuths: int = 18
    """Azimuths per ring of the viewpoint grid (ids ``azimuths*(ring-1) + k + 1``); the initial
    frame turns the grid by whole azimuth steps."""


VIEW_FRAMES = ("absolute", "initial")


class PolicyOutput(NamedTuple):
    actions: torch.Tensor
    """(B,) long, 0 = Stop, v = viewpoint id."""
    log_prob: torch.Tensor
    """(B,) joint log-probability of ``actions``."""
    entropy: torch.Tensor
    """(B,) entropy of the joint distribution over the M + 1 actions."""
    stop_logit: torch.Tensor
    """(B,) Bernoulli logit of Stop."""
    view_logits: torch.Tensor
    """(B, M) view logits, -inf where observed or unavailable."""


class ActionPolicy(nn.Module):
    """MLP trunk over [LayerNorm(state), history embedding] with a stop and a view head."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        if cfg.view_frame not in VIEW_FRAMES:
            raise ValueError(f"view_frame must be {' or '.join(VIEW_FRAMES)}, not {cfg.view_frame!r}")
        if cfg.view_frame == "initial" and (cfg.azimuths < 1 or cfg.num_views % cfg.azimuths):
            raise ValueError(f"{cfg.num_views} viewpoints are not whole rings of {cfg.azimuths} azimuths")
        self.cfg = cfg
        self.state_norm = nn.LayerNorm(cfg.state_dim)
        in_dim = cfg.state_dim
        if cfg.use_history:
            self.history = nn.Sequential(nn.Linear(cfg.num_views, cfg.history_dim), nn.GELU())
            in_dim += cfg.history_dim
        trunk: list[nn.Module] = []
        for _ in range(cfg.layers):
            trunk += [nn.Linear(in_dim, cfg.hidden), nn.GELU()]
            in_dim = cfg.hidden
        self.trunk = nn.Sequential(*trunk)
        self.stop_head = nn.Linear(in_dim, 1)
        self.view_head = nn.Linear(in_dim, cfg.num_views)

    def frame_ids(self, initial: torch.Tensor | None, num_rows: int) -> torch.Tensor | None:
        """(B, M) long: the 0-based viewpoint index at each slot of the policy's frame, or None
        in the absolute frame.  ``initial`` (B,) long viewpoint ids 1..M."""
        if self.cfg.view_frame == "absolute":
            return None
        if initial is None or initial.shape != (num_rows,):
            raise ValueError("a policy in the initial view's frame needs the initial view id of every row")
        A = self.cfg.azimuths
        slot = torch.arange(self.cfg.num_views, device=initial.device)
        turn = (initial.long() - 1) % A
        return slot // A * A + (slot % A + turn[:, None]) % A

    def logits(
        self, state: torch.Tensor, observed: torch.Tensor, available: torch.Tensor,
        initial: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """state (B, D_state), observed/available (B, M) bool, initial (B,) long viewpoint ids
        (needed in the initial frame) -> stop logit (B,), masked view logits (B, M) per
        viewpoint id, -inf on observed or unavailable views."""
        frame = self.frame_ids(initial, len(state))
        x = self.state_norm(state.detach())
        if self.cfg.use_history:
            seen = observed if frame is None else observed.gather(1, frame)
            x = torch.cat([x, self.history(seen.to(x.dtype))], dim=-1)
        h = self.trunk(x)
        view = self.view_head(h)
        if frame is not None:  # slot j of the frame -> viewpoint frame[:, j]
            view = torch.empty_like(view).scatter_(1, frame, view)
        selectable = available & ~observed
        view = view.masked_fill(~selectable, float("-inf"))
        return self.stop_head(h).squeeze(-1), view

    def joint_log_probs(
        self, state: torch.Tensor, observed: torch.Tensor, available: torch.Tensor,
        initial: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, M+1) joint log-probabilities of [Stop, view 1..M]; -inf on masked views.

        A row with no selectable view puts all mass on Stop.
        """
        stop_logit, view = self.logits(state, observed, available, initial)
        return _joint(stop_logit, view)

    def evaluate(
        self,
        state: torch.Tensor,
        observed: torch.Tensor,
        available: torch.Tensor,
        initial: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        greedy: bool = False,
        generator: torch.Generator | None = None,
    ) -> PolicyOutput:
        """Pick actions (``actions=None``) or re-score the given ``actions`` (B,) long.

        Picking is greedy (our rule: Stop if p_stop >= 0.5, else the best unseen view) or
        sampled from the joint distribution with ``generator``.
        """
        stop_logit, view = self.logits(state, observed, available, initial)
        logp = _joint(stop_logit, view)
        if actions is None:
            if greedy:
                best = view.argmax(-1) + 1
                no_view = torch.isinf(view).all(-1)
                stop = (stop_logit >= 0) | no_view  # sigmoid(logit) >= 0.5
                actions = torch.where(stop, torch.zeros_like(best), best)
            else:
                actions = torch.multinomial(logp.detach().exp(), 1, generator=generator).squeeze(-1)
        actions = actions.long()
        chosen = logp.gather(1, actions[:, None]).squeeze(1)
        p = logp.exp()
        entropy = -(p * torch.where(p > 0, logp, torch.zeros_like(logp))).sum(-1)
        return PolicyOutput(actions, chosen, entropy, stop_logit, view)

    # --- persistence -------------------------------------------------------------------
    def save(self, directory: str | Path, extra: dict | None = None) -> None:
        """Write a ``kind="policy"`` checkpoint folder (config.json + model.safetensors)."""
        save_checkpoint(directory, self, POLICY_KIND, asdict(self.cfg), extra=extra)

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu") -> ActionPolicy:
        """Rebuild and load a saved policy; a bad folder raises one UserError line."""
        meta, state, _ = read_checkpoint(directory, POLICY_KIND)
        try:
            cfg = PolicyConfig(**meta["config"])
        except TypeError as exc:
            raise UserError(f"checkpoint config does not describe a policy ({exc})", Path(directory) / CONFIG) from None
        policy = cls(cfg)
        load_state_strict(policy, state, Path(directory) / WEIGHTS)
        return policy.to(device)


def _joint(stop_logit: torch.Tensor, view: torch.Tensor) -> torch.Tensor:
    no_view = torch.isinf(view).all(-1, keepdim=True)
    # a row with nothing selectable: finite dummy logits, then all mass on Stop
    view_logp = F.log_softmax(torch.where(no_view, torch.zeros_like(view), view), dim=-1)
    view_logp = view_logp.masked_fill(torch.isinf(view), float("-inf"))
    log_stop = F.logsigmoid(stop_logit)[:, None]
    log_cont = F.logsigmoid(-stop_logit)[:, None] + view_logp
    log_stop = torch.where(no_view, torch.zeros_like(log_stop), log_stop)
    return torch.cat([log_stop, log_cont], dim=-1)


def expected_gain_stop(view_logits: torch.Tensor, view_tau: float, stop_cost: float) -> torch.Tensor:
    """Stop where the view head's expected gain of its best selectable view, ``view_tau * max
    logit``, is at most ``stop_cost`` (ours): (B, M) gain logits (-inf where not selectable) ->
    (B,) bool; a row with no selectable view stops.  The target ``--stop-target gain`` teaches."""
    return view_tau * view_logits.amax(1) <= stop_cost


def sft_loss(
    policy: ActionPolicy,
    state: torch.Tensor,
    observed: torch.Tensor,
    available: torch.Tensor,
    actions: torch.Tensor,
    continue_weight: float = 1.0,
    view_gain: torch.Tensor | None = None,
    view_tau: float = 0.01,
    initial: torch.Tensor | None = None,
    stop_cost: float | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L_SFT = BCE(stop) + CE(view) over oracle decisions (SPEC §8).

    ``actions`` (B,) long oracle labels (0 = Stop).  BCE averages over all decisions, CE over
    the Continue ones, with observed and unavailable views masked.  ``continue_weight``
    weights the Continue decisions in the BCE (a weighted mean; 1 = SPEC §8's plain BCE).

    ``view_gain`` (B, M), the oracle's look-ahead gain of every view it scored (NaN elsewhere),
    replaces the CE (ours): the view logits regress onto ``gain / view_tau`` (mean squared
    error over every scored view of every decision), so the view head ranks views by the gain
    they bring on average in a state, not by how often they win the oracle's argmax (over ~50
    noisy gains, a view whose gain varies more wins it more often, whatever its mean).  The policy's view
    distribution is then ``softmax(expected gain / view_tau)``.  The term is still named
    ``ce`` in the returned parts.

    ``stop_cost`` (with ``view_gain``; ours) replaces the oracle's Stop labels: the stop head
    learns to stop where the view head's own expected gain of its best view, ``view_tau * max
    logit`` (detached), is at most ``stop_cost``, the price of a view.  The oracle stops on the
    best of ~50 *realized* look-ahead gains and on the ground-truth IoU, which the state hardly
    shows (docs/experiments.md, "The policy's heads"); the expected gain is a function of the state by construction.
    """
    stop_logit, view = policy.logits(state, observed, available, initial)
    if stop_cost is not None:
        if view_gain is None:
            raise ValueError("stop_cost needs view_gain: the stop target is the view head's expected gain")
        stop = expected_gain_stop(view.detach(), view_tau, stop_cost)
    else:
        stop = actions == 0
    stop_target = stop.to(stop_logit.dtype)
    w = torch.where(stop, 1.0, continue_weight).to(stop_logit.dtype)
    bce = (F.binary_cross_entropy_with_logits(stop_logit, stop_target, reduction="none") * w).sum() / w.sum()
    if view_gain is not None:
        scored = ~torch.isnan(view_gain) & torch.isfinite(view)
        target = torch.nan_to_num(view_gain.to(view.dtype)) / view_tau
        ce = F.mse_loss(view[scored], target[scored]) if scored.any() else stop_logit.sum() * 0
        return bce + ce, {"bce": float(bce.detach()), "ce": float(ce.detach())}
    cont = actions > 0
    # a batch of only Stop labels has no view term (zero, but still part of the graph)
    ce = F.cross_entropy(view[cont], actions[cont] - 1) if cont.any() else stop_logit.sum() * 0
    return bce + ce, {"bce": float(bce.detach()), "ce": float(ce.detach())}
