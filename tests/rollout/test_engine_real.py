"""The engine and env on the real Localizer + FeatureCache at tiny sizes."""

import pytest
import torch
from gymnasium.utils.env_checker import check_env

from activegeo.env import ActiveGeoEnv
from activegeo.geometry.pose_prior import ViewTracks
from activegeo.models.feature_cache import FeatureCache
from activegeo.policy import ActionPolicy, PolicyConfig
from activegeo.rollout.engine import EpisodeBatch, EpisodeSpec, run_episodes
from activegeo.rollout.policies import LearnedPolicy, OraclePolicy
from models.helpers import DUAL_REID, TINY, MemoryReader, random_prompt, tiny_localizer

M, SAT = 6, TINY["sat_px"]


def _world(n_scenes=4, per_scene=3, **model):
    loc = tiny_localizer(**model).eval()
    scenes = [f"s{i}" for i in range(n_scenes)]
    reader = MemoryReader(scenes, num_views=M, unavailable={"s1": [4]})
    cache = FeatureCache(loc, reader, "cpu")
    g = torch.Generator().manual_seed(0)
    eps = []
    for s in scenes:
        for _ in range(per_scene):
            xy = torch.rand(2, generator=g) * (SAT - 16)
            eps.append(EpisodeSpec(len(eps), s, 1 + len(eps) % 3, tuple(float(v) for v in (*xy, *(xy + 14)))))
    return loc, cache, eps, random_prompt(len(eps))


def _policy(loc):
    torch.manual_seed(1)
    pi = ActionPolicy(PolicyConfig(state_dim=loc.state_dim, num_views=M, hidden=32))
    with torch.no_grad():
        pi.stop_head.bias.fill_(-1.0)
    return pi


def test_batched_equals_sequential_with_the_real_localizer():
    loc, cache, eps, prompt = _world()
    for policy in (LearnedPolicy(_policy(loc)), OraclePolicy(stop_iou=0.99, min_gain=-1.0)):
        a = run_episodes(loc, cache, eps, prompt, policy, SAT, batch_size=32)
        b = run_episodes(loc, cache, eps, prompt, policy, SAT, batch_size=1)
        assert sum(r.num_views for r in a) > len(a)
        for x, y in zip(a, b, strict=True):
            assert x.views == y.views
            assert abs(x.final_iou - y.final_iou) < 1e-4
            if x.scene == "s1":
                assert 4 not in x.views


def test_unseen_views_stay_private_with_the_real_localizer():
    loc, cache, eps, prompt = _world(n_scenes=3, per_scene=1)
    policy = LearnedPolicy(_policy(loc))
    before = run_episodes(loc, cache, eps, prompt, policy, SAT)
    for rec in before:
        feats = cache.get(rec.scene)
        for v in set(range(1, M + 1)) - set(rec.views):
            feats.views[v - 1] = torch.randn_like(feats.views[v - 1]) * 5
    after = run_episodes(loc, cache, eps, prompt, policy, SAT)
    for x, y in zip(before, after, strict=True):
        assert [d.action for d in x.decisions] == [d.action for d in y.decisions]
        assert x.boxes == y.boxes


def test_env_checker_with_the_real_localizer():
    loc, cache, eps, prompt = _world(n_scenes=2, per_scene=1)
    check_env(ActiveGeoEnv(loc, cache, eps, prompt, SAT), skip_render_check=True)


def test_a_zero_satellite_prior_changes_nothing_and_a_sharp_one_moves_every_box_there():
    loc, cache, eps, prompt = _world(n_scenes=2, per_scene=2)
    policy = OraclePolicy(stop_iou=0.99, min_gain=-1.0)  # its lookahead decodes with the prior too
    plain = run_episodes(loc, cache, eps, prompt, policy, SAT)
    zeros = run_episodes(loc, cache, eps, prompt, policy, SAT, sat_log_prior=torch.zeros(len(eps), 36))
    for a, b in zip(zeros, plain, strict=True):  # equal up to the map's re-normalization
        assert a.views == b.views and torch.allclose(torch.tensor(a.boxes), torch.tensor(b.boxes), atol=1e-3)
    sharp = torch.full((len(eps), 36), -1e4)
    sharp[:, 14] = 0.0  # cell (row 2, col 2) of the 6 x 6 grid: centre (20, 20) px of 48
    for rec in run_episodes(loc, cache, eps, prompt, policy, SAT, sat_log_prior=sharp):
        for x0, y0, x1, y1 in rec.boxes:
            assert 16 <= (x0 + x1) / 2 <= 24 and 16 <= (y0 + y1) / 2 <= 24


def test_restarting_rows_of_a_batch_with_a_prior_needs_their_prior():
    loc, cache, eps, prompt = _world(n_scenes=1, per_scene=2)
    tokens, pad = loc.encode_prompt(prompt)
    batch = EpisodeBatch(loc, cache, eps, tokens.detach(), pad.clone(), SAT, sat_log_prior=torch.zeros(2, 36))
    rows = torch.tensor([1])
    with pytest.raises(ValueError, match="sat_log_prior"):
        batch.restart(rows, [eps[0]], tokens[:1].detach(), pad[:1])
    batch.restart(rows, [eps[0]], tokens[:1].detach(), pad[:1], torch.zeros(1, 36))
    # row 1 now runs episode 0 (batch 1 vs batch 2 kernels: equal to rounding)
    assert torch.allclose(torch.tensor(batch.records[1].boxes), torch.tensor(batch.records[0].boxes), atol=1e-3)


def test_each_read_view_gets_its_own_band_and_restarted_rows_need_theirs():
    loc, cache, eps, prompt = _world(n_scenes=1, per_scene=2)
    tokens, pad = loc.encode_prompt(prompt)
    n = loc.view_grid[0] * loc.view_grid[1]
    bands = torch.zeros(2, M, n)
    bands[:, 2, 5] = -1e4  # view 3 of both rows: all but rule out cell 5
    bands[1, 3] = -50.0 * torch.arange(n)  # view 4 of row 1: a steep ramp
    batch = EpisodeBatch(loc, cache, eps, tokens.detach(), pad.clone(), SAT, view_log_prior=bands)
    rows, views = torch.tensor([0, 1]), torch.tensor([3, 4])
    before = batch.Q.clone()
    batch.observe(rows, views)
    with torch.no_grad():
        for r, v in zip(rows.tolist(), views.tolist(), strict=True):
            expect = loc.update_query(before[r:r + 1], batch.pad[r:r + 1], cache.get(eps[r].scene).views[v - 1][None],
                                      view_log_prior=bands[r:r + 1, v - 1])
            torch.testing.assert_close(batch.Q[r:r + 1], expect, atol=1e-5, rtol=1e-5)
            plain = loc.update_query(before[r:r + 1], batch.pad[r:r + 1], cache.get(eps[r].scene).views[v - 1][None])
            assert not torch.allclose(batch.Q[r:r + 1], plain, atol=1e-4)
    with pytest.raises(ValueError, match="view_log_prior"):
        batch.restart(torch.tensor([1]), [eps[0]], tokens[:1].detach(), pad[:1])
    batch.restart(torch.tensor([1]), [eps[0]], tokens[:1].detach(), pad[:1], view_log_prior=bands[:1])


def test_a_read_view_s_tracks_join_the_prior_of_its_decode_every_later_one_and_the_lookahead():
    loc, cache, eps, prompt = _world(n_scenes=1, per_scene=2, **DUAL_REID)
    tokens, pad = loc.encode_prompt(prompt)
    n = loc.view_grid[0] * loc.view_grid[1]
    g = torch.Generator().manual_seed(0)
    tracks = ViewTracks(torch.softmax(3 * torch.randn(M, n, 36, generator=g), -1), 0.25, band_scale=4.0)
    prior, bands = torch.randn(2, 36, generator=g), torch.randn(2, M, n, generator=g)
    eps = [EpisodeSpec(e.episode, e.scene, e.initial_view, e.gt_box) for e in eps]

    def batch(view_tracks):
        return EpisodeBatch(loc, cache, eps, tokens.detach(), pad.clone(), SAT, sat_log_prior=prior,
                            view_log_prior=bands, view_tracks=view_tracks)

    rows, first, second = torch.tensor([0, 1]), torch.tensor([3, 4]), torch.tensor([5, 6])
    b = batch(tracks)
    ahead = b._lookahead(rows, first[:, None], torch.ones(2, 1, dtype=torch.bool))[:, 0]
    expect = prior.clone()
    for views in (first, second):
        q = b.Q.clone()
        b.observe(rows, views)
        with torch.no_grad():
            logits = torch.cat([loc.reid_logits(q[r:r + 1], b.pad[r:r + 1], cache.get(eps[r].scene).views[v - 1][None])
                                for r, v in zip(rows.tolist(), views.tolist(), strict=True)])
        expect = expect + tracks.log_prior(views, logits, bands[rows, views - 1])
        torch.testing.assert_close(b.prior, expect, atol=1e-4, rtol=1e-4)
    assert [r.ious[1] for r in b.records] == pytest.approx(ahead.tolist(), abs=1e-5)
    plain, zero = batch(None), batch(ViewTracks(tracks.cells, 0.0))
    for other in (plain, zero):
        other.observe(rows, first)
    boxes = {name: torch.tensor([r.boxes[:2] for r in x.records]) for name, x in (("b", b), ("plain", plain), ("zero", zero))}
    torch.testing.assert_close(boxes["zero"], boxes["plain"], atol=1e-4, rtol=0)
    assert not torch.allclose(boxes["b"][:, 1], boxes["plain"][:, 1], atol=1e-3)
    with pytest.raises(ValueError, match="sat_log_prior"):
        EpisodeBatch(loc, cache, eps, tokens.detach(), pad.clone(), SAT, view_tracks=tracks)
