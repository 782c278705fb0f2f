import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from activegeo.env import ENV_ID, ActiveGeoEnv
from activegeo.rollout.rewards import RewardConfig, step_rewards
from rollout.fakes import random_world

SAT = 64


def _env(**kw):
    loc, cache, eps, prompt = random_world(num_scenes=3, num_views=8, unavailable={1: [2]})
    return ActiveGeoEnv(loc, cache, eps, prompt, SAT, **kw)


def test_env_checker_passes():
    env = _env()
    check_env(env, skip_render_check=True)
    assert env.action_space.n == 9
    assert env.observation_space["state"].shape == (13,)


def test_registered_id_builds_the_env():
    loc, cache, eps, prompt = random_world(num_scenes=1, num_views=8)
    env = gym.make(ENV_ID, localizer=loc, cache=cache, episodes=eps, prompt=prompt, sat_px=SAT)
    obs, info = env.reset(seed=0)
    assert obs["observed"].sum() == 1 and info["action_mask"][0] == 1
    assert obs["observed"][obs["initial_view"] - 1] == 1  # the prompted view is the observed one


def test_info_leaves_episode_to_record_episode_statistics():
    env = gym.wrappers.RecordEpisodeStatistics(_env(reward=RewardConfig(lam=0.02)))
    _, info = env.reset(seed=0)
    assert "episode" not in info and isinstance(info["episode_id"], int)
    total, steps, done = 0.0, 0, False
    while not done:
        legal = np.flatnonzero(env.unwrapped.action_masks()[1:]) + 1
        _, r, done, _, info = env.step(int(legal[0]) if steps < 2 else 0)
        total, steps = total + r, steps + 1
    assert info["episode"]["l"] == steps == 3 and info["episode"]["r"] == pytest.approx(total)


def test_sequential_reset_walks_the_episodes_in_order():
    env = _env(sequential=True)
    ids = [env.reset()[1]["episode_id"] for _ in range(len(env.episodes) + 1)]
    assert ids == [e.episode for e in env.episodes] + [env.episodes[0].episode]


def test_rewards_follow_the_spec_and_masks_track_history():
    env = _env(reward=RewardConfig(lam=0.02))
    obs, info = env.reset(options={"episode": 2})  # scene s001, view 2 unavailable
    assert info["action_mask"][2] == 0 and np.array_equal(info["action_mask"].astype(bool), env.action_masks())
    rewards, ious, views = [], [info["iou"]], [int(np.flatnonzero(obs["observed"])[0]) + 1]
    rng = np.random.default_rng(0)
    done = False
    while not done:
        legal = np.flatnonzero(env.action_masks()[1:]) + 1
        action = int(rng.choice(legal))
        obs, r, done, truncated, info = env.step(action)
        assert not truncated and obs["observed"][action - 1] == 1
        rewards.append(r)
        views.append(action)
        ious.append(info["iou"])
    assert info["num_views"] == 7 == len(views)
    rec = env.unwrapped._batch.records[0]
    expected = step_rewards(rec.ious, rec.rhos, rec.views, False, RewardConfig(lam=0.02))
    np.testing.assert_allclose(rewards, expected)
    assert rec.views == views and rec.ious == pytest.approx(ious)


def test_stop_and_masked_actions_end_the_episode():
    env = _env()
    obs, _ = env.reset(options={"episode": 0})
    _, r, done, _, info = env.step(0)
    assert r == 0.0 and done and info["num_views"] == 1
    obs, _ = env.reset(options={"episode": 0})
    seen = int(np.flatnonzero(obs["observed"])[0]) + 1
    _, r, done, _, info = env.step(seen)
    assert done and info["invalid_action"] and r == 0.0
