"""A Gymnasium ``VectorEnv`` over the batched episode engine: ``num_envs`` episodes step
together in one :class:`~activegeo.rollout.engine.EpisodeBatch`, one localizer call per step.

Per env the conventions of :mod:`activegeo.env.gym_env`: action 0 = Stop, i = viewpoint i
(a masked action is taken as Stop and flagged in ``info["invalid_action"]``); observations
``state`` (N, D_state) float32 and ``observed`` (N, M) int8; ``info["action_mask"]``
(N, M + 1) int8 (:meth:`ActiveGeoVectorEnv.action_masks` as bool); ``info["episode_id"]``,
``iou``, ``num_views``, ``box`` (N, 4) xyxy satellite pixels, each with its ``_key`` mask.

Autoreset: ``AutoresetMode.NEXT_STEP``, Gymnasium 1.x's default (also ``SyncVectorEnv``'s):
the step after an env terminated resets it, ignores its action and returns its first
observation with reward 0 and ``terminated = truncated = False``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from activegeo.env.gym_env import observation_space
from activegeo.env.world import load_world
from activegeo.geometry.pose_prior import ViewTracks
from activegeo.rollout.engine import MAX_OBSERVATIONS, STOP, EpisodeBatch, EpisodeSpec, prior_rows
from activegeo.rollout.rewards import RewardConfig, continue_reward, gain_reference


class ActiveGeoVectorEnv(VectorEnv):
    """``num_envs`` envs over ``episodes`` (each with ``gt_box``) and their ``prompt`` rows.

    Each reset draws an episode per env with the env's seeded generator, or, with
    ``sequential=True``, env j takes ``episodes[j::num_envs]`` in order (wrapping): exactly
    what ``SyncVectorEnv`` of ``ActiveGeoEnv(episodes[j::num_envs], sequential=True)`` runs.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        localizer,
        cache,
        episodes: Sequence[EpisodeSpec],
        prompt,
        sat_px: int,
        num_envs: int = 8,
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
        if num_envs < 1 or (sequential and len(episodes) < num_envs):
            raise ValueError(f"num_envs={num_envs} needs 1..{len(episodes)} envs for {len(episodes)} episodes")
        self.loc, self.cache, self.prompt = localizer, cache, prompt
        # (len(episodes), Ns) and (len(episodes), M, N), each or None: see EpisodeBatch
        self.sat_log_prior, self.view_log_prior = sat_log_prior, view_log_prior
        self.view_tracks = view_tracks  # dataset-wide, not per episode: see EpisodeBatch
        self.episodes, self.sat_px, self.max_obs = list(episodes), sat_px, max_obs
        self.reward_cfg, self.angles_deg = reward or RewardConfig(), angles_deg
        if self.reward_cfg.lam_move and angles_deg is None:
            raise ValueError("lam_move needs the viewpoint angle matrix")
        self.num_envs, self.sequential = num_envs, sequential
        self._cursor = np.zeros(num_envs, dtype=np.int64)
        self._batch = self._new_batch()  # for the spaces; reset() starts the first episodes
        self._cursor[:] = 0
        state_dim, m = self._batch.state.shape[1], self._batch.num_views
        self.single_observation_space = observation_space(state_dim, m)
        self.single_action_space = spaces.Discrete(m + 1)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=np.bool_)

    @classmethod
    def from_paths(cls, data: str | Path, localizer: str | Path, num_envs: int = 8, split: str = "train",
                   prompt: str = "P+B+L", lam: float = 0.01, lam_move: float = 0.0, delta_rho: bool = True, gain_over: str = "best",
                   max_episodes: int | None = None, device: str = "cpu", pose_prior: bool = False,
                   epipolar: bool = False, view_tracks: float = 0.0, **kw) -> ActiveGeoVectorEnv:
        """Dataset root + localizer run folder -> vector env (see :func:`activegeo.env.world.load_world`)."""
        w = load_world(data, localizer, split, prompt, max_episodes, device, pose_prior, epipolar, view_tracks)
        return cls(w.localizer, w.cache, w.episodes, w.prompt, w.sat_px, num_envs,
                   RewardConfig(lam, lam_move, delta_rho, gain_over), angles_deg=w.angles_deg,
                   sat_log_prior=w.sat_log_prior, view_log_prior=w.view_log_prior, view_tracks=w.view_tracks, **kw)

    # --- episodes ---------------------------------------------------------------------------
    def _draw(self, envs: np.ndarray) -> np.ndarray:
        """Episode indices (K,) for the envs (K,) that start a new episode."""
        if not self.sequential:
            return self.np_random.integers(len(self.episodes), size=len(envs))
        counts = (len(self.episodes) - envs + self.num_envs - 1) // self.num_envs  # len(episodes[j::N])
        index = envs + self.num_envs * (self._cursor[envs] % counts)
        self._cursor[envs] += 1
        return index

    def _prompt(self, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            return self.loc.encode_prompt(self.prompt.take(torch.as_tensor(index)))

    def _prior(self, index: np.ndarray) -> dict[str, torch.Tensor | None]:
        return prior_rows(index, self.sat_log_prior, self.view_log_prior)

    def _new_batch(self) -> EpisodeBatch:
        index = self._draw(np.arange(self.num_envs))
        tokens, pad = self._prompt(index)
        return EpisodeBatch(self.loc, self.cache, [self.episodes[i] for i in index], tokens, pad,
                            self.sat_px, self.max_obs, view_tracks=self.view_tracks, **self._prior(index))

    # --- observations -----------------------------------------------------------------------
    def action_masks(self) -> np.ndarray:
        """(N, M + 1) bool: Stop and, while an episode runs, every unseen available viewpoint."""
        b = self._batch
        views = (b.available & ~b.observed & b.live[:, None]).cpu().numpy()
        return np.concatenate([np.ones((self.num_envs, 1), dtype=np.bool_), views], axis=1)

    def _obs(self) -> dict[str, np.ndarray]:
        return {"state": self._batch.state.cpu().numpy().astype(np.float32),
                "observed": self._batch.observed.cpu().numpy().astype(np.int8),
                "initial_view": np.array([e.initial_view for e in self._batch.episodes], dtype=np.int64)}

    def _info(self, invalid: np.ndarray) -> dict:
        recs = self._batch.records
        info = {"action_mask": self.action_masks().astype(np.int8),
                "episode_id": np.array([r.episode for r in recs], dtype=np.int64),
                "iou": np.array([r.ious[-1] for r in recs]),
                "num_views": np.array([r.num_views for r in recs], dtype=np.int64),
                "box": np.array([r.boxes[-1] for r in recs])}
        every = np.ones(self.num_envs, dtype=np.bool_)
        info |= {f"_{k}": every for k in list(info)}
        if invalid.any():
            info |= {"invalid_action": invalid, "_invalid_action": invalid}
        return info

    # --- the Gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._batch = self._new_batch()
        self._autoreset[:] = False
        return self._obs(), self._info(np.zeros(self.num_envs, dtype=np.bool_))

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.int64).reshape(self.num_envs)
        b, n = self._batch, self.num_envs
        rows = np.flatnonzero(~self._autoreset)
        masks = self.action_masks()
        a = actions[rows]
        legal = (a >= 0) & (a < masks.shape[1])
        legal[legal] = masks[rows[legal], a[legal]]
        chosen = np.where(legal, a, STOP)
        b.apply(torch.as_tensor(rows, device=b.live.device), torch.as_tensor(chosen))
        b.settle()
        rewards = np.zeros(n)
        rewards[rows[chosen != STOP]] = self._rewards(rows[chosen != STOP])
        terminated = np.zeros(n, dtype=np.bool_)
        terminated[rows] = ~b.live[torch.as_tensor(rows, device=b.live.device)].cpu().numpy()
        restart = np.flatnonzero(self._autoreset)
        if len(restart):
            index = self._draw(restart)
            tokens, pad = self._prompt(index)
            b.restart(torch.as_tensor(restart), [self.episodes[i] for i in index], tokens, pad,
                      **self._prior(index))
        invalid = np.zeros(n, dtype=np.bool_)
        invalid[rows] = ~legal
        self._autoreset = terminated
        return self._obs(), rewards, terminated, np.zeros(n, dtype=np.bool_), self._info(invalid)

    def _rewards(self, rows: np.ndarray) -> np.ndarray:
        """Reward of the Continue just taken by each of ``rows`` (SPEC §9, as ``step_rewards``)."""
        if len(rows) == 0:
            return np.zeros(0)
        recs = [self._batch.records[r] for r in rows]
        # the IoU and centre distance each row's last Continue is measured against
        refs = [gain_reference(r.ious, r.rhos, self.reward_cfg.gain_over) for r in recs]
        u_max, rho_min = np.array([u[-1] for u, _ in refs]), np.array([rho[-1] for _, rho in refs])
        cost = np.full(len(recs), self.reward_cfg.lam)
        if self.reward_cfg.lam_move:
            prev, new = np.array([r.views[-2:] for r in recs]).T
            cost += self.reward_cfg.lam_move * self.angles_deg[prev - 1, new - 1]
        return continue_reward(u_max, [r.ious[-1] for r in recs], rho_min, [r.rhos[-1] for r in recs],
                               cost, self.reward_cfg.delta_rho)


def make_vector_env(data: str | Path | None = None, num_envs: int = 8, **kw) -> ActiveGeoVectorEnv:
    """The registered ``vector_entry_point``: :meth:`ActiveGeoVectorEnv.from_paths` when
    ``data`` is given, else the object form."""
    if data is not None:
        return ActiveGeoVectorEnv.from_paths(data, num_envs=num_envs, **kw)
    return ActiveGeoVectorEnv(num_envs=num_envs, **kw)
