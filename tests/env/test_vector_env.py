"""The vector env against SyncVectorEnv of single envs on the same episodes (fake world)."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from activegeo.env import ENV_ID, ActiveGeoEnv, ActiveGeoVectorEnv
from activegeo.rollout.rewards import RewardConfig
from rollout.fakes import random_world

SAT, N = 64, 4


def _world():
    return random_world(num_scenes=5, num_views=6, unavailable={1: [2], 3: [1, 4]})


REWARD = RewardConfig(lam=0.02)


def _pair(reward=REWARD):
    loc, cache, eps, prompt = _world()
    vec = ActiveGeoVectorEnv(loc, cache, eps, prompt, SAT, num_envs=N, reward=reward, sequential=True)
    index = [torch.arange(j, len(eps), N) for j in range(N)]
    fns = [lambda i=i: ActiveGeoEnv(loc, cache, [eps[k] for k in i], prompt.take(i), SAT, reward=reward,
                                    sequential=True) for i in index]
    return vec, SyncVectorEnv(fns)


def test_autoreset_mode_is_gymnasiums_default_and_declared():
    vec, sync = _pair()
    assert vec.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.single_action_space == sync.single_action_space == gym.spaces.Discrete(7)
    assert vec.observation_space == sync.observation_space


@pytest.mark.parametrize("reward", [REWARD, RewardConfig(lam=0.02, gain_over="last")], ids=["best", "last"])
def test_steps_like_sync_vector_env_of_single_envs(reward):
    vec, sync = _pair(reward)
    obs_v, info_v = vec.reset(seed=0)
    obs_s, info_s = sync.reset(seed=0)
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(40):
        np.testing.assert_allclose(obs_v["state"], obs_s["state"], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(obs_v["observed"], obs_s["observed"])
        np.testing.assert_array_equal(obs_v["initial_view"], obs_s["initial_view"])
        np.testing.assert_array_equal(info_v["action_mask"], info_s["action_mask"])
        np.testing.assert_array_equal(info_v["episode_id"], info_s["episode_id"])
        # a random legal action per env; now and then an illegal one (taken as Stop)
        actions = [int(rng.choice(np.flatnonzero(m))) for m in info_v["action_mask"]]
        if rng.random() < 0.2:
            actions[0] = int(np.flatnonzero(obs_v["observed"][0])[0]) + 1
        obs_v, r_v, term_v, trunc_v, info_v = vec.step(actions)
        obs_s, r_s, term_s, trunc_s, info_s = sync.step(actions)
        # rewards are IoU gains of float32 boxes: one batch of N and N batches of one may round a box's
        # last bit differently (seen on an AVX512 CPU: 3.5e-9), as the states' tolerance allows
        np.testing.assert_allclose(r_v, r_s, atol=1e-6)
        np.testing.assert_array_equal(term_v, term_s)
        assert not trunc_v.any() and not trunc_s.any()
        np.testing.assert_array_equal(info_v.get("invalid_action", np.zeros(N, bool)),
                                      info_s.get("invalid_action", np.zeros(N, bool)))
        ends += int(term_v.sum())
    assert ends >= 10  # several autoresets happened


def test_next_step_autoreset_ignores_the_action_and_starts_an_episode():
    vec, _ = _pair()
    obs, info = vec.reset(seed=0)
    _, r, term, _, info = vec.step(np.zeros(N, dtype=np.int64))  # everyone stops
    assert term.all() and (r == 0).all() and (info["action_mask"][:, 1:] == 0).all()
    first = info["episode_id"].copy()
    obs, r, term, _, info = vec.step(np.ones(N, dtype=np.int64))  # ignored: these envs reset
    assert not term.any() and (r == 0).all() and (obs["observed"].sum(1) == 1).all()
    assert (info["episode_id"] != first).all() and (info["num_views"] == 1).all()


def test_make_vec_and_record_episode_statistics():
    loc, cache, eps, prompt = _world()
    vec = gym.make_vec(ENV_ID, num_envs=3, localizer=loc, cache=cache, episodes=eps, prompt=prompt, sat_px=SAT)
    assert isinstance(vec, ActiveGeoVectorEnv) and vec.num_envs == 3
    env = gym.wrappers.vector.RecordEpisodeStatistics(vec)
    env.reset(seed=1)
    _, r, term, _, info = env.step([1, 0, 0])  # view 1 may be masked for some env: then Stop
    assert term[1] and term[2]
    assert info["_episode"][1] and info["episode"]["l"][1] == 1 and info["episode"]["r"][1] == 0.0


def test_bad_sizes_are_refused():
    loc, cache, eps, prompt = _world()
    with pytest.raises(ValueError, match="num_envs"):
        ActiveGeoVectorEnv(loc, cache, eps, prompt, SAT, num_envs=len(eps) + 1, sequential=True)
