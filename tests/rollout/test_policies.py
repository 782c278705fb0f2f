import pytest
import torch

from activegeo.rollout.engine import EpisodeSpec, run_episodes
from activegeo.rollout.policies import (
    BestOrderPolicy,
    FixedKPolicy,
    PassivePolicy,
    RandomPolicy,
    choose_best_order,
)

from .fakes import FakeCache, FakeLocalizer, FakePrompt, FakeSceneFeatures, box_tokens, random_world

SAT = 64


def test_fixed_k_rows_share_the_same_views():
    loc, cache, eps, prompt = random_world(num_scenes=4, num_views=10, unavailable={1: [3, 7]})
    runs = {k: run_episodes(loc, cache, eps, prompt, FixedKPolicy(k), SAT) for k in (1, 2, 3, 4)}
    for i, ep in enumerate(eps):
        longest = runs[4][i].views
        assert len(set(longest)) == 4 and longest[0] == ep.initial_view
        for k in (1, 2, 3):
            assert runs[k][i].views == longest[:k]
        if ep.scene == "s001":
            assert not {3, 7} & set(longest)
    passive = run_episodes(loc, cache, eps, prompt, PassivePolicy(), SAT)
    assert all(r.views == [e.initial_view] for r, e in zip(passive, eps, strict=True))


def test_random_k_is_uniform_in_one_to_four_and_follows_the_shared_order():
    pol = FixedKPolicy("random")
    ks = [pol.episode_k(e) for e in range(4000)]
    assert set(ks) == {1, 2, 3, 4}
    assert sum(ks) / len(ks) == pytest.approx(2.5, abs=0.06)
    loc, cache, eps, prompt = random_world(num_scenes=4)
    four = run_episodes(loc, cache, eps, prompt, FixedKPolicy(4), SAT)
    rand = run_episodes(loc, cache, eps, prompt, pol, SAT)
    for a, b, e in zip(four, rand, eps, strict=True):
        assert b.views == a.views[: pol.episode_k(e.episode)]
    with pytest.raises(ValueError):
        FixedKPolicy(0)


def test_random_policy_stops_at_its_rate():
    loc, cache, eps, prompt = random_world(num_scenes=20, episodes_per_scene=5)
    recs = run_episodes(loc, cache, eps, prompt, RandomPolicy(stop_prob=0.5, seed=1), SAT)
    first = [r.decisions[0].action == 0 for r in recs]
    assert 0.3 < sum(first) / len(first) < 0.7
    never = run_episodes(loc, cache, eps, prompt, RandomPolicy(stop_prob=0.0), SAT)
    assert all(r.num_views == 7 for r in never)


def _order_world(num_episodes=6, M=6):
    """Every scene: view 3 hits the target exactly, view 5 half-way, the rest miss."""
    gt = (0.5, 0.5, 0.2, 0.2)
    miss = (0.2, 0.2, 0.1, 0.1)
    half = (0.55, 0.5, 0.2, 0.2)
    per_view = [miss] * M
    per_view[2], per_view[4] = gt, half
    views = torch.stack([box_tokens(b) for b in per_view])
    scenes = {
        f"s{i}": FakeSceneFeatures(torch.zeros(4, 8), views, torch.ones(M, dtype=torch.bool))
        for i in range(num_episodes)
    }
    xyxy = tuple(float(x) * SAT for x in (0.4, 0.4, 0.6, 0.6))
    eps = [EpisodeSpec(i, f"s{i}", 1 + (i % 2), xyxy) for i in range(num_episodes)]  # start on a miss
    prompt = FakePrompt(torch.zeros(num_episodes, 2), torch.zeros(num_episodes, 4))
    return FakeLocalizer(scripted=True), FakeCache(scenes), eps, prompt


def test_best_order_is_chosen_on_train_and_replayed_by_its_policy():
    loc, cache, eps, prompt = _order_world()
    best = choose_best_order(loc, cache, eps, prompt, SAT, batch_size=4)
    assert best.order[0] == 3 and best.num_views == 2
    assert best.miou_by_views[0] == 0 and best.miou_by_views[1] == pytest.approx(1.0)
    recs = run_episodes(loc, cache, eps, prompt, best.policy(), SAT)
    assert all(r.views[1:] == [3] for r in recs)
    assert sum(r.final_iou for r in recs) / len(recs) == pytest.approx(best.miou_by_views[1])


def test_best_order_skips_observed_views():
    loc, cache, eps, prompt = _order_world()
    recs = run_episodes(loc, cache, eps, prompt, BestOrderPolicy([1, 3, 5], num_views=3), SAT)
    for r in recs:
        assert r.views == ([1, 3] if r.views[0] == 1 else [2, 1, 3])
