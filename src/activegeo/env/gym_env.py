"""A Gymnasium environment over the episode engine: ``activegeo/ActiveGeo-v0``.

Actions: ``Discrete(M + 1)``, 0 = Stop, i = fly to viewpoint i.  Observation: a Dict with
``"state"`` (D_state,) float32, the localizer's detached state embedding, and
``"observed"`` (M,) int8, the observation history (1 = observed), and ``"initial_view"``, the
prompted viewpoint id 1..M (what a policy in the initial view's frame turns by).  ``info["action_mask"]``
(M + 1,) int8 and :meth:`ActiveGeoEnv.action_masks` (bool) mark legal actions, the
conventions of Gymnasium's Taxi and of MaskablePPO; Stop is always legal.  A masked action
(an observed or unavailable viewpoint) is taken as Stop, with ``info["invalid_action"]``.

Reward per SPEC §9 (:func:`activegeo.rollout.rewards.step_rewards`): 0 for Stop, the
gain-cost reward for Continue.  The episode terminates on Stop, after the 7th observation,
or when no viewpoint is left; it is never truncated.  ``info`` holds ``episode_id`` (the
dataset's episode number; ``"episode"`` belongs to Gymnasium's ``RecordEpisodeStatistics``),
the current ``iou``, ``num_views`` and ``box`` (xyxy satellite pixels).

Build it from paths, ``gym.make(ENV_ID, data=DIR, localizer=RUN, split="train",
prompt="P+B+L", lam=0.01)``, or from objects (:meth:`ActiveGeoEnv.__init__`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from activegeo.env.world import load_world
from activegeo.geometry.pose_prior import ViewTracks
from activegeo.rollout.engine import MAX_OBSERVATIONS, STOP, EpisodeBatch, EpisodeSpec, prior_rows
from activegeo.rollout.rewards import RewardConfig, step_rewards


def observation_space(state_dim: int, num_views: int) -> spaces.Dict:
    """The Dict space of one env: ``state`` (D,) float32, ``observed`` (M,) int8 and
    ``initial_view`` (an int64 id 1..M)."""
    return spaces.Dict({"state": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
                        "observed": spaces.MultiBinary(num_views),
                        "initial_view": spaces.Discrete(num_views, start=1)})


class ActiveGeoEnv(gym.Env):
    """One episode at a time from ``episodes`` (each needs ``gt_box``) and its ``prompt`` rows.

    ``reset(options={"episode": i})`` picks episode index i; otherwise one is drawn with the
    env's seeded generator, or, with ``sequential=True``, the next one in order (wrapping).
    ``angles_deg`` (M, M) is needed when ``reward.lam_move`` > 0.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        localizer,
        cache,
        episodes: Sequence[EpisodeSpec],
        prompt,
        sat_px: int,
        reward: RewardConfig | None = None,
        max_obs: int = MAX_OBSERVATIONS,
        angles_deg: np.ndarray | None = None,
        sequential: bool = False,
        sat_log_prior: torch.Tensor | None = None,
        view_log_prior: torch.Tensor | None = None,
        view_tracks: ViewTracks | None = None,
    ):
        if not episodes or any(e.gt_box is None for e in episodes):
            raise ValueError("the environment needs episodes with ground-truth boxes")
        self.loc, self.cache, self.prompt = localizer, cache, prompt
        # (len(episodes), Ns) and (len(episodes), M, N), each or None: see EpisodeBatch
        self.sat_log_prior, self.view_log_prior = sat_log_prior, view_log_prior
        self.view_tracks = view_tracks  # dataset-wide, not per episode: see EpisodeBatch
        self.episodes, self.sat_px, self.max_obs = list(episodes), sat_px, max_obs
        self.reward_cfg, self.angles_deg = reward or RewardConfig(), angles_deg
        self.sequential, self._next = sequential, 0
        self._batch = self._start(0)
        self.observation_space = observation_space(self._batch.state.shape[1], self._batch.num_views)
        self.action_space = spaces.Discrete(self._batch.num_views + 1)
        self._done = False

    @classmethod
    def from_paths(cls, data: str | Path, localizer: str | Path, split: str = "train", prompt: str = "P+B+L",
                   lam: float = 0.01, lam_move: float = 0.0, delta_rho: bool = True, gain_over: str = "best",
                   max_episodes: int | None = None, device: str = "cpu", pose_prior: bool = False,
                   epipolar: bool = False, view_tracks: float = 0.0, **kw) -> ActiveGeoEnv:
        """Dataset root + localizer run folder -> env over the split's episodes (see
        :func:`activegeo.env.world.load_world`); ``kw`` as in ``__init__``."""
        w = load_world(data, localizer, split, prompt, max_episodes, device, pose_prior, epipolar, view_tracks)
        return cls(w.localizer, w.cache, w.episodes, w.prompt, w.sat_px,
                   RewardConfig(lam, lam_move, delta_rho, gain_over), angles_deg=w.angles_deg,
                   sat_log_prior=w.sat_log_prior, view_log_prior=w.view_log_prior, view_tracks=w.view_tracks, **kw)

    def _start(self, index: int) -> EpisodeBatch:
        with torch.no_grad():
            tokens, pad = self.loc.encode_prompt(self.prompt.take(torch.tensor([index])))
        return EpisodeBatch(self.loc, self.cache, [self.episodes[index]], tokens, pad, self.sat_px, self.max_obs,
                            view_tracks=self.view_tracks, **prior_rows([index], self.sat_log_prior, self.view_log_prior))

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "state": self._batch.state[0].cpu().numpy().astype(np.float32),
            "observed": self._batch.observed[0].cpu().numpy().astype(np.int8),
            "initial_view": np.int64(self._batch.episodes[0].initial_view),
        }

    def action_masks(self) -> np.ndarray:
        """(M + 1,) bool: Stop and every unseen available viewpoint."""
        b = self._batch
        views = (b.available[0] & ~b.observed[0]).cpu().numpy()
        if self._done:
            views[:] = False
        return np.concatenate([[True], views])

    def _info(self) -> dict:
        rec = self._batch.records[0]
        info = {"action_mask": self.action_masks().astype(np.int8), "episode_id": rec.episode}
        info.update(iou=rec.ious[-1], num_views=rec.num_views, box=np.asarray(rec.boxes[-1]))
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "episode" in options:
            index = int(options["episode"])
            if not 0 <= index < len(self.episodes):
                raise ValueError(f"episode index {index} outside 0..{len(self.episodes) - 1}")
        elif self.sequential:
            index, self._next = self._next, (self._next + 1) % len(self.episodes)
        else:
            index = int(self.np_random.integers(len(self.episodes)))
        self._batch = self._start(index)
        self._done = False
        return self._obs(), self._info()

    def step(self, action):
        if self._done:  # stepping a finished episode changes nothing
            return self._obs(), 0.0, True, False, self._info()
        action = int(action)
        invalid = not (0 <= action < self.action_space.n and self.action_masks()[action])
        rows = torch.zeros(1, dtype=torch.long, device=self._batch.observed.device)
        chosen = STOP if invalid else action
        self._batch.apply(rows, torch.tensor([chosen]))
        rec = self._batch.records[0]
        reward = 0.0
        if chosen != STOP:
            reward = float(step_rewards(rec.ious, rec.rhos, rec.views, False, self.reward_cfg, self.angles_deg)[-1])
        self._done = chosen == STOP or len(self._batch.settle()) == 0
        info = self._info()
        if invalid:
            info["invalid_action"] = True
        return self._obs(), reward, self._done, False, info


def make_env(data: str | Path | None = None, **kw) -> ActiveGeoEnv:
    """The registered entry point: :meth:`ActiveGeoEnv.from_paths` when ``data`` is given,
    else the object form ``ActiveGeoEnv(localizer, cache, episodes, prompt, sat_px, ...)``."""
    return ActiveGeoEnv.from_paths(data, **kw) if data is not None else ActiveGeoEnv(**kw)
