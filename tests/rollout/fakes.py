"""A tiny stand-in for the Localizer and FeatureCache APIs of docs/interfaces.md.

``FakeLocalizer`` implements encode_prompt / init_query / update_query / decode /
state_embedding with small random weights, so the engine, policies and env can be tested
without the real models.  With ``scripted=True`` the query simply carries the latest view's
first token, read as a normalized cxcywh box plus a score logit, so a test can decide
exactly which box every view yields (``box_tokens``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from activegeo.rollout.engine import EpisodeSpec


@dataclass
class FakePrompt:
    """The PromptBatch fields the fake uses: point (B, 2) normalized xy, box (B, 4) xyxy."""

    point: torch.Tensor
    box: torch.Tensor

    def take(self, index: torch.Tensor) -> FakePrompt:
        return FakePrompt(self.point[index], self.box[index])


@dataclass
class FakeSceneFeatures:
    sat: torch.Tensor  # (Ns, d)
    views: torch.Tensor  # (M, N, d)
    available: torch.Tensor  # (M,) bool


class FakeCache:
    def __init__(self, scenes: dict[str, FakeSceneFeatures]):
        self.scenes = scenes

    def get(self, scene: str) -> FakeSceneFeatures:
        return self.scenes[scene]


class FakeLocalizer(nn.Module):
    def __init__(self, d: int = 8, num_queries: int = 3, scripted: bool = False, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.d, self.scripted, self.nq = d, scripted, num_queries
        self.point_proj = nn.Parameter(torch.randn(2, d, generator=g))
        self.box_proj = nn.Parameter(torch.randn(4, d, generator=g))
        self.attn = nn.Parameter(torch.randn(d, d, generator=g) / d**0.5)
        self.mv = nn.Parameter(torch.randn(d, d, generator=g) / d**0.5)
        self.box_head = nn.Parameter(torch.randn(num_queries, d, 4, generator=g) / d**0.5)
        self.sat_head = nn.Parameter(torch.randn(num_queries, d, 4, generator=g) / d**0.5)
        self.score_head = nn.Parameter(torch.randn(num_queries, d, generator=g))

    def encode_prompt(self, prompt: FakePrompt):
        tokens = torch.stack([prompt.point @ self.point_proj, prompt.box @ self.box_proj], dim=1)
        return tokens, torch.zeros(tokens.shape[:2], dtype=torch.bool)

    def init_query(self, prompt_tokens, prompt_pad, view_tokens):
        if self.scripted:
            return view_tokens[:, :1].expand(-1, prompt_tokens.shape[1], -1).clone()
        attn = torch.softmax(prompt_tokens @ self.attn @ view_tokens.transpose(1, 2), dim=-1)
        return prompt_tokens + attn @ view_tokens

    def update_query(self, Q, prompt_pad, view_tokens):
        if self.scripted:
            return view_tokens[:, :1].expand(-1, Q.shape[1], -1).clone()
        return Q + torch.tanh(view_tokens.mean(1, keepdim=True) @ self.mv)

    def decode(self, Q, prompt_pad, sat_tokens, sat_index=None):
        if sat_index is not None:  # the Localizer protocol: distinct satellites + row index
            sat_tokens = sat_tokens[sat_index]
        q = Q.mean(1)  # (B, d)
        if self.scripted:
            boxes = torch.stack([q[:, :4], torch.tensor([0.5, 0.5, 0.1, 0.1]).expand(len(q), 4)], 1)
            logits = torch.stack([q[:, 4], -q[:, 4]], 1)
        else:
            s = sat_tokens.mean(1)
            raw = torch.einsum("bd,qdf->bqf", q, self.box_head) + torch.einsum("bd,qdf->bqf", s, self.sat_head)
            raw = torch.sigmoid(raw)
            boxes = torch.cat([0.2 + 0.6 * raw[..., :2], 0.05 + 0.3 * raw[..., 2:]], -1)
            logits = torch.einsum("bd,qd->bq", q, self.score_head)
        return {"pred_logits": logits, "pred_boxes": boxes, "sat_attn": sat_tokens.mean(-1)}

    def state_embedding(self, Q, prompt_pad, out):
        idx = out["pred_logits"].argmax(-1)
        rows = torch.arange(len(idx))
        box = out["pred_boxes"][rows, idx]
        score = out["pred_logits"][rows, idx].sigmoid()[:, None]
        return torch.cat([Q.mean(1), box, score], -1).detach()

    @property
    def state_dim(self) -> int:
        return self.d + 5


def box_tokens(cxcywh, score_logit: float = 5.0, d: int = 8, n: int = 2) -> torch.Tensor:
    """(N, d) view tokens that make the scripted fake predict ``cxcywh`` (normalized)."""
    t = torch.zeros(n, d)
    t[0, :4] = torch.tensor(cxcywh, dtype=torch.float32)
    t[0, 4] = score_logit
    return t


def random_world(
    num_scenes: int = 6,
    episodes_per_scene: int = 2,
    num_views: int = 10,
    d: int = 8,
    tokens: int = 3,
    sat_px: int = 64,
    unavailable: dict[int, list[int]] | None = None,
    seed: int = 0,
):
    """Random fake localizer + cache + episodes + prompts; scene i lacks ``unavailable[i]``."""
    g = torch.Generator().manual_seed(seed)
    loc = FakeLocalizer(d=d, seed=seed)
    scenes = {}
    for i in range(num_scenes):
        avail = torch.ones(num_views, dtype=torch.bool)
        for v in (unavailable or {}).get(i, []):
            avail[v - 1] = False
        views = torch.randn(num_views, tokens, d, generator=g) * avail[:, None, None]
        scenes[f"s{i:03d}"] = FakeSceneFeatures(torch.randn(5, d, generator=g), views, avail)
    episodes = []
    for i in range(num_scenes):
        for _ in range(episodes_per_scene):
            init = int(torch.randint(1, num_views + 1, (1,), generator=g))
            while not scenes[f"s{i:03d}"].available[init - 1]:
                init = init % num_views + 1
            c = torch.rand(2, generator=g) * 0.6 + 0.2
            w = float(torch.rand(1, generator=g)) * 0.2 + 0.1
            gt = [(c[0] - w / 2) * sat_px, (c[1] - w / 2) * sat_px, (c[0] + w / 2) * sat_px, (c[1] + w / 2) * sat_px]
            episodes.append(EpisodeSpec(len(episodes), f"s{i:03d}", init, tuple(float(x) for x in gt)))
    n = len(episodes)
    prompt = FakePrompt(torch.rand(n, 2, generator=g), torch.rand(n, 4, generator=g))
    return loc, FakeCache(scenes), episodes, prompt
