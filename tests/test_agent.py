"""The agent API drives the caller's acquire() exactly as the engine drives the cache."""

import dataclasses

import numpy as np
import pytest
import torch

from activegeo.agent import Agent
from activegeo.data.dataset import GeoDataset
from activegeo.eval.run import evaluate
from activegeo.geometry.pose_prior import pose_prior_for
from activegeo.models.checkpoint import checkpoint_dir, save_localizer
from activegeo.models.localizer import build_localizer
from activegeo.models.tokenizer import WordTokenizer
from activegeo.policy.policy import ActionPolicy, PolicyConfig
from activegeo.rollout.policies import LearnedPolicy
from activegeo.train.common import publish_checkpoint
from activegeo.utils.errors import UserError

TINY = {"d": 32, "ffn": 64, "num_queries": 4, "decoder_layers": 1, "cnn_widths": [8, 16, 32]}


@pytest.fixture(scope="module")
def agent_and_data(tiny_dataset, tmp_path_factory):
    torch.manual_seed(0)
    ds = GeoDataset(tiny_dataset, "test")
    train = GeoDataset(tiny_dataset, "train")
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    sizes = {"uav_px": ds.load_view(ds.scenes[0], 1).shape[1], "sat_px": ds.load_satellite(ds.scenes[0]).shape[1]}
    loc = build_localizer(**TINY, **sizes, vocab_size=tok.vocab_size).eval()
    policy = ActionPolicy(PolicyConfig(state_dim=loc.state_dim, num_views=ds.num_views, hidden=32))
    with torch.no_grad():  # bias towards continuing so the test sees several acquisitions
        policy.stop_head.bias.fill_(-3.0)
    root = tmp_path_factory.mktemp("agent")
    save_localizer(checkpoint_dir(root / "loc", 1), loc, tok)
    publish_checkpoint(root / "loc", 1, done=True)
    policy.save(checkpoint_dir(root / "pol", 1))
    publish_checkpoint(root / "pol", 1, done=True)
    return Agent.load(localizer=root / "loc", policy=root / "pol"), ds


def test_agent_matches_the_engine_and_acquires_only_chosen_views(agent_and_data):
    agent, ds = agent_and_data
    for ep in ds.episodes[:5]:
        asked = []

        def acquire(view_id, scene=ep.scene, asked=asked):
            asked.append(view_id)
            return ds.load_view(scene, view_id)

        prompt = {"point": ep.point, "box": list(ep.box), "text": ep.text}
        res = agent.localize(ds.load_satellite(ep.scene), ds.load_view(ep.scene, ep.initial_view), prompt,
                             acquire, initial_view=ep.initial_view)
        assert res.views[0] == ep.initial_view
        assert asked == res.views[1:]
        assert len(res.boxes) == len(res.views) <= 7
        s = ds.load_satellite(ep.scene).shape[0]
        assert all(0 <= v <= s + 1e-6 for v in res.box)
        _, recs = evaluate(agent.loc, agent.tok, ds, LearnedPolicy(agent.policy.policy), "P+B+L", episodes=[ep],
                           precision="fp32")  # the agent runs in fp32
        assert recs[0].views == res.views
        np.testing.assert_allclose(recs[0].boxes[-1], res.box, atol=1e-4)


@pytest.mark.parametrize("epipolar", [True, False])
def test_agent_with_the_pose_prior_matches_the_evaluation_with_it(agent_and_data, epipolar):
    agent, ds = agent_and_data
    prior = pose_prior_for(ds, agent.loc.sat_grid)
    for ep in ds.episodes[:3]:
        prompt = {"point": ep.point, "box": list(ep.box), "text": ep.text}
        res = agent.localize(ds.load_satellite(ep.scene), ds.load_view(ep.scene, ep.initial_view), prompt,
                             lambda v, scene=ep.scene: ds.load_view(scene, v), initial_view=ep.initial_view,
                             pose_prior=prior, epipolar=epipolar)
        _, recs = evaluate(agent.loc, agent.tok, ds, LearnedPolicy(agent.policy.policy), "P+B+L", episodes=[ep],
                           precision="fp32", pose_prior=True, epipolar=epipolar)
        assert recs[0].views == res.views
        np.testing.assert_allclose(recs[0].boxes, res.boxes, atol=1e-4)
    with pytest.raises(UserError, match="satellite grid"):
        agent.localize(ds.load_satellite(ep.scene), ds.load_view(ep.scene, ep.initial_view), prompt,
                       lambda v: ds.load_view(ep.scene, v), initial_view=ep.initial_view,
                       pose_prior=dataclasses.replace(prior, sat_grid=(3, 3)))


def test_agent_rescales_boxes_to_the_callers_satellite(agent_and_data):
    agent, ds = agent_and_data
    ep = ds.episodes[0]
    sat = ds.load_satellite(ep.scene)
    big = np.repeat(np.repeat(sat, 2, axis=0), 2, axis=1)
    prompt = {"point": ep.point}
    small = agent.localize(sat, ds.load_view(ep.scene, ep.initial_view), prompt,
                           lambda v: ds.load_view(ep.scene, v), initial_view=ep.initial_view, max_obs=1)
    large = agent.localize(big, ds.load_view(ep.scene, ep.initial_view), prompt,
                           lambda v: ds.load_view(ep.scene, v), initial_view=ep.initial_view, max_obs=1)
    assert small.views == large.views == [ep.initial_view]
    # the model sees (almost) the same image, so the box doubles with the satellite
    np.testing.assert_allclose(large.box, 2 * np.asarray(small.box), atol=3.0)


@pytest.mark.parametrize("prompt,msg", [
    ({"point": (-3, 5)}, "outside"),
    ({"point": (float("nan"), 5)}, "finite"),
    ({"box": (10, 10, 5, 20)}, "x0 < x1"),
    ({}, "at least one"),
])
def test_agent_rejects_bad_prompts(agent_and_data, prompt, msg):
    agent, ds = agent_and_data
    ep = ds.episodes[0]
    with pytest.raises(UserError, match=msg):
        agent.localize(ds.load_satellite(ep.scene), ds.load_view(ep.scene, ep.initial_view), prompt,
                       lambda v: ds.load_view(ep.scene, v))


def test_an_agent_whose_localizer_has_a_track_head_reads_later_views_through_it(tiny_dataset, tmp_path):
    from activegeo.models.checkpoint import load_trained_localizer
    from models.helpers import DUAL_REID, untrained_run

    ds = GeoDataset(tiny_dataset, "test")
    loc, tok, _ = load_trained_localizer(untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID))
    head = loc.enable_track_head(6.25, hidden=4)
    torch.manual_seed(1)
    torch.nn.init.normal_(head.net[-1].weight, std=2.0)  # a correction that moves the tracks
    save_localizer(checkpoint_dir(tmp_path / "head", 1), loc, tok)
    publish_checkpoint(tmp_path / "head", 1, done=True)
    policy = ActionPolicy(PolicyConfig(state_dim=loc.state_dim, num_views=ds.num_views, hidden=32))
    with torch.no_grad():  # continue: later views are what the head reads
        policy.stop_head.bias.fill_(-3.0)
    policy.save(checkpoint_dir(tmp_path / "pol", 1))
    publish_checkpoint(tmp_path / "pol", 1, done=True)
    agent = Agent.load(localizer=tmp_path / "head", policy=tmp_path / "pol")
    assert agent.loc.track_head is not None
    prior = pose_prior_for(ds, agent.loc.sat_grid)
    ep = ds.episodes[0]
    prompt = {"point": ep.point, "box": list(ep.box), "text": ep.text}
    res = agent.localize(ds.load_satellite(ep.scene), ds.load_view(ep.scene, ep.initial_view), prompt,
                         lambda v: ds.load_view(ep.scene, v), initial_view=ep.initial_view, pose_prior=prior)
    pol = LearnedPolicy(agent.policy.policy)
    _, with_head = evaluate(agent.loc, agent.tok, ds, pol, "P+B+L", episodes=[ep], precision="fp32",
                            pose_prior=True, epipolar=True, view_tracks=0.25)
    assert len(res.views) > 1 and with_head[0].views == res.views
    np.testing.assert_allclose(with_head[0].boxes, res.boxes, atol=1e-4)
    agent.loc.track_head = None  # the same localizer's plain match answers otherwise
    _, plain = evaluate(agent.loc, agent.tok, ds, pol, "P+B+L", episodes=[ep], precision="fp32",
                        pose_prior=True, epipolar=True, view_tracks=0.25)
    # both fly the same second view (chosen from the first view's state); the head moves its answer
    assert plain[0].views[:2] == with_head[0].views[:2]
    # (an untrained decoder moves little: ~2e-4 px here; without the head the same computation gives equal bits)
    assert np.abs(np.subtract(plain[0].boxes[1], with_head[0].boxes[1])).max() > 1e-5
