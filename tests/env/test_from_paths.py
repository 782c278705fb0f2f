"""``gym.make`` / ``gym.make_vec`` from a dataset folder and a localizer run (tiny preset)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from activegeo.data.dataset import GeoDataset
from activegeo.env import ENV_ID, ActiveGeoVectorEnv
from activegeo.models.checkpoint import checkpoint_dir, save_localizer
from activegeo.models.localizer import build_localizer
from activegeo.models.tokenizer import WordTokenizer
from activegeo.train.common import publish_checkpoint
from activegeo.utils.errors import UserError

TINY = {"d": 32, "ffn": 64, "num_queries": 4, "decoder_layers": 1, "cnn_widths": [8, 16, 32]}


@pytest.fixture(scope="module")
def localizer_run(tiny_dataset, tmp_path_factory):
    torch.manual_seed(0)
    train = GeoDataset(tiny_dataset, "train")
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    sizes = {"uav_px": train.load_view(train.scenes[0], 1).shape[1],
             "sat_px": train.load_satellite(train.scenes[0]).shape[1]}
    run = tmp_path_factory.mktemp("env_loc") / "run"
    save_localizer(checkpoint_dir(run, 1), build_localizer(**TINY, **sizes, vocab_size=tok.vocab_size), tok)
    publish_checkpoint(run, 1, done=True)
    return run


def test_three_episodes_under_record_episode_statistics(tiny_dataset, localizer_run):
    env = gym.make(ENV_ID, data=tiny_dataset, localizer=localizer_run, split="train", prompt="P+B+L", lam=0.01)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    train = GeoDataset(tiny_dataset, "train")
    assert env.action_space.n == train.num_views + 1
    for seed in range(3):
        _, info = env.reset(seed=seed)
        assert info["episode_id"] in {e.episode for e in train.episodes}
        total, done, steps = 0.0, False, 0
        while not done:  # one more view, then stop
            mask = info["action_mask"]
            action = int(np.flatnonzero(mask[1:])[0]) + 1 if steps == 0 else 0
            _, r, done, _, info = env.step(action)
            total, steps = total + r, steps + 1
        assert info["episode"]["l"] == 2 and info["episode"]["r"] == pytest.approx(total)
        assert info["num_views"] == 2 and 0.0 <= info["iou"] <= 1.0


def test_make_vec_from_paths_and_bad_paths(tiny_dataset, localizer_run, tmp_path):
    vec = gym.make_vec(ENV_ID, num_envs=4, data=tiny_dataset, localizer=localizer_run, split="val", prompt="P+B")
    assert isinstance(vec, ActiveGeoVectorEnv)
    obs, info = vec.reset(seed=0)
    assert obs["state"].shape[0] == 4 and info["action_mask"].shape == (4, vec.single_action_space.n)
    with pytest.raises(UserError, match="dataset folder does not exist"):
        gym.make(ENV_ID, data=tmp_path / "nope", localizer=localizer_run)
    with pytest.raises(UserError, match="prompt must be"):
        gym.make(ENV_ID, data=tiny_dataset, localizer=localizer_run, prompt="X")


def test_envs_from_paths_with_the_pose_prior_add_each_prompt_s_prior(tiny_dataset, localizer_run):
    from activegeo.env import ActiveGeoEnv
    from activegeo.env.world import load_world

    world = load_world(tiny_dataset, localizer_run, "train", "P+B+L", pose_prior=True)
    assert world.sat_log_prior.shape == (len(world.episodes), world.localizer.sat_grid[0] * world.localizer.sat_grid[1])
    assert load_world(tiny_dataset, localizer_run, "train", "P+B+L").sat_log_prior is None
    plain = ActiveGeoEnv.from_paths(tiny_dataset, localizer_run, sequential=True)
    prior = ActiveGeoEnv.from_paths(tiny_dataset, localizer_run, sequential=True, pose_prior=True)
    assert torch.equal(prior.sat_log_prior, world.sat_log_prior)
    boxes = [env.reset(seed=0)[1]["box"] for env in (plain, prior)]
    assert not np.allclose(boxes[0], boxes[1])
    vec = ActiveGeoVectorEnv.from_paths(tiny_dataset, localizer_run, num_envs=2, pose_prior=True)
    vec.reset(seed=0)
    assert vec._batch.prior is not None


def test_envs_from_paths_with_the_epipolar_band_carry_each_prompt_s_bands(tiny_dataset, localizer_run):
    from activegeo.env import ActiveGeoEnv
    from activegeo.env.world import load_world

    world = load_world(tiny_dataset, localizer_run, "train", "P+B+L", pose_prior=True, epipolar=True)
    gh, gw = world.localizer.view_grid
    assert world.view_log_prior.shape == (len(world.episodes), world.angles_deg.shape[0], gh * gw)
    assert load_world(tiny_dataset, localizer_run, "train", "P+B+L", pose_prior=True).view_log_prior is None
    with pytest.raises(UserError, match="needs the pose prior"):
        load_world(tiny_dataset, localizer_run, "train", "P+B+L", epipolar=True)
    env = ActiveGeoEnv.from_paths(tiny_dataset, localizer_run, sequential=True, pose_prior=True, epipolar=True)
    assert torch.equal(env.view_log_prior, world.view_log_prior)
    env.reset(seed=0)
    assert torch.equal(env._batch.band[0], world.view_log_prior[0])
    vec = ActiveGeoVectorEnv.from_paths(tiny_dataset, localizer_run, num_envs=2, pose_prior=True, epipolar=True)
    vec.reset(seed=0)
    assert vec._batch.band is not None


def test_envs_from_paths_with_view_tracks_carry_the_dataset_s_tracks(tiny_dataset, localizer_run):
    from activegeo.env import ActiveGeoEnv
    from activegeo.env.world import load_world

    world = load_world(tiny_dataset, localizer_run, "train", "P+B+L", pose_prior=True, epipolar=True, view_tracks=0.25)
    gh, gw = world.localizer.view_grid
    m = world.angles_deg.shape[0]
    assert world.view_tracks.weight == 0.25 and world.view_tracks.cells.shape[:2] == (m, gh * gw)
    assert load_world(tiny_dataset, localizer_run, "train", "P+B+L", pose_prior=True).view_tracks is None
    with pytest.raises(UserError, match="view tracks needs the pose prior"):
        load_world(tiny_dataset, localizer_run, "train", "P+B+L", view_tracks=0.25)
    with pytest.raises(UserError, match="weight must be a number >= 0"):
        load_world(tiny_dataset, localizer_run, "train", "P+B+L", pose_prior=True, view_tracks=-1.0)
    env = ActiveGeoEnv.from_paths(tiny_dataset, localizer_run, pose_prior=True, view_tracks=0.25)
    env.reset(seed=0)
    assert env._batch.tracks is env.view_tracks and env.view_tracks.weight == 0.25
    vec = ActiveGeoVectorEnv.from_paths(tiny_dataset, localizer_run, num_envs=2, pose_prior=True, view_tracks=0.25)
    vec.reset(seed=0)
    assert vec._batch.tracks is vec.view_tracks
