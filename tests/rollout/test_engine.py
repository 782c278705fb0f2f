import copy

import numpy as np
import pytest
import torch

from activegeo.eval.metrics import summarize
from activegeo.geometry import boxes as bx
from activegeo.policy import ActionPolicy, PolicyConfig
from activegeo.rollout.engine import EpisodeSpec, run_episodes
from activegeo.rollout.policies import (
    FixedKPolicy,
    LearnedPolicy,
    OracleLabelledPolicy,
    OraclePolicy,
    RandomPolicy,
)

from .fakes import FakeCache, FakeLocalizer, FakePrompt, FakeSceneFeatures, box_tokens, random_world

SAT = 64


class AlwaysFirst:
    """Continue to the lowest selectable id, forever."""

    def decide(self, ctx):
        return (ctx.available & ~ctx.observed).float().argmax(1) + 1


def _learned(loc, M, seed=0, stop_bias=-1.0):
    torch.manual_seed(seed)
    pi = ActionPolicy(PolicyConfig(state_dim=loc.state_dim, num_views=M, hidden=32, history_dim=8))
    with torch.no_grad():
        pi.stop_head.bias.fill_(stop_bias)
    return pi


def _metrics(records):
    return summarize([r.final_iou for r in records], [r.num_views for r in records])


def test_seven_observation_limit_and_no_decision_after_the_last():
    loc, cache, eps, prompt = random_world(num_scenes=2, num_views=10)
    for rec in run_episodes(loc, cache, eps, prompt, AlwaysFirst(), SAT):
        assert rec.num_views == 7 and len(set(rec.views)) == 7
        assert rec.stop_reason == "limit"
        assert [d.step for d in rec.decisions] == [1, 2, 3, 4, 5, 6]
        assert len(rec.ious) == len(rec.boxes) == 7


def test_episode_ends_when_no_view_is_left():
    loc, cache, eps, prompt = random_world(num_scenes=2, num_views=5, unavailable={0: [2, 4]})
    for rec in run_episodes(loc, cache, eps, prompt, AlwaysFirst(), SAT):
        expected = 3 if rec.scene == "s000" else 5
        assert rec.num_views == expected and rec.stop_reason == "no_views_left"
        assert len(rec.decisions) == expected - 1
        if rec.scene == "s000":
            assert not {2, 4} & set(rec.views)


def test_records_hold_pixel_boxes_ious_and_rescorable_log_probs():
    loc, cache, eps, prompt = random_world()
    pi = _learned(loc, 10)
    records = run_episodes(loc, cache, eps, prompt, LearnedPolicy(pi, greedy=False, generator=torch.Generator().manual_seed(0)), SAT)
    assert any(r.num_views > 1 for r in records)
    for rec, ep in zip(records, eps, strict=True):
        assert rec.views[0] == ep.initial_view and rec.episode == ep.episode
        gt = torch.tensor(ep.gt_box, dtype=torch.float64)
        for box, u in zip(rec.boxes, rec.ious, strict=True):
            assert bx.is_inside(torch.tensor(box), SAT, SAT)
            assert u == pytest.approx(float(bx.iou(torch.tensor(box, dtype=torch.float64), gt)))
        for d in rec.decisions:
            again = pi.evaluate(d.state[None], d.observed[None], d.available[None], actions=torch.tensor([d.action]))
            assert float(again.log_prob.detach()) == pytest.approx(d.log_prob, abs=1e-5)
        row = rec.to_json()
        assert row["final_iou"] == rec.ious[-1] and row["actions"] == [d.action for d in rec.decisions]


@pytest.mark.parametrize("make_policy", ["learned", "oracle", "random", "fixed"])
def test_batched_and_one_at_a_time_agree(make_policy):
    loc, cache, eps, prompt = random_world(num_scenes=8, episodes_per_scene=3)
    policy = {
        "learned": lambda: LearnedPolicy(_learned(loc, 10)),
        "oracle": lambda: OraclePolicy(),
        "random": lambda: RandomPolicy(seed=3),
        "fixed": lambda: FixedKPolicy("random"),
    }[make_policy]()
    batched = run_episodes(loc, cache, eps, prompt, policy, SAT, batch_size=64)
    single = run_episodes(loc, cache, eps, prompt, policy, SAT, batch_size=1)
    pairs = [(a.action, b.action) for ra, rb in zip(batched, single, strict=True) for a, b in zip(ra.decisions, rb.decisions, strict=False)]
    same = sum(a == b for a, b in pairs) / len(pairs)
    assert same >= 0.999
    mb, ms = _metrics(batched), _metrics(single)
    for k in ("miou", "acc25", "acc50", "avg_views"):
        assert abs(mb[k] - ms[k]) <= 1e-3


def test_unseen_view_features_do_not_change_learned_actions():
    loc, cache, eps, prompt = random_world(num_scenes=6, episodes_per_scene=1)
    policy = LearnedPolicy(_learned(loc, 10, stop_bias=-0.5))
    before = run_episodes(loc, cache, eps, prompt, policy, SAT)
    assert sum(r.num_views for r in before) > len(before)
    changed = copy.deepcopy(cache)
    for rec in before:
        feats = changed.scenes[rec.scene]
        unseen = [v for v in range(1, 11) if v not in rec.views]
        g = torch.Generator().manual_seed(99)
        feats.views[[v - 1 for v in unseen]] = torch.randn(len(unseen), *feats.views.shape[1:], generator=g) * 10
    after = run_episodes(loc, changed, eps, prompt, policy, SAT)
    for a, b in zip(before, after, strict=True):
        assert [d.action for d in a.decisions] == [d.action for d in b.decisions]
        assert a.views == b.views and a.boxes == b.boxes


def _scripted_world(view_boxes, gt_cxcywh, initial_view=1):
    """One scene whose view v makes the scripted localizer predict ``view_boxes[v - 1]``."""
    M = len(view_boxes)
    views = torch.stack([box_tokens(b) for b in view_boxes])
    cache = FakeCache({"s": FakeSceneFeatures(torch.zeros(4, 8), views, torch.ones(M, dtype=torch.bool))})
    gt = bx.cxcywh_to_xyxy(torch.tensor(gt_cxcywh, dtype=torch.float64)) * SAT
    ep = EpisodeSpec(0, "s", initial_view, tuple(float(x) for x in gt))
    prompt = FakePrompt(torch.zeros(1, 2), torch.zeros(1, 4))
    return FakeLocalizer(scripted=True), cache, [ep], prompt


def test_oracle_takes_the_best_view_then_stops_above_the_iou_threshold():
    gt = (0.5, 0.5, 0.2, 0.2)
    off = [(0.5 + 0.05 * (v % 3 + 1), 0.5, 0.2, 0.2) for v in range(8)]  # partly overlapping boxes
    off[4] = gt  # view 5: exactly the target
    loc, cache, eps, prompt = _scripted_world(off, gt)
    rec = run_episodes(loc, cache, eps, prompt, OraclePolicy(), SAT)[0]
    assert rec.views == [1, 5] and rec.stop_reason == "policy"
    assert rec.ious[-1] == pytest.approx(1.0)
    assert [d.action for d in rec.decisions] == [5, 0]


def test_oracle_stops_when_no_gain_beats_the_threshold():
    gt = (0.5, 0.5, 0.2, 0.2)
    init = (0.55, 0.5, 0.2, 0.2)  # IoU 0.6
    slightly = (0.548, 0.5, 0.2, 0.2)  # gain about 0.01 <= 0.015
    loc, cache, eps, prompt = _scripted_world([init] + [slightly] * 5, gt)
    rec = run_episodes(loc, cache, eps, prompt, OraclePolicy(), SAT)[0]
    assert rec.views == [1] and rec.decisions[0].action == 0
    loose = run_episodes(loc, cache, eps, prompt, OraclePolicy(min_gain=0.005), SAT)[0]
    assert loose.views[:2] == [1, 2]


def test_the_labelled_policy_flies_its_actor_and_scores_every_unseen_view_whatever_the_iou():
    gt = (0.5, 0.5, 0.2, 0.2)
    off = [(0.5 + 0.05 * (v % 3 + 1), 0.5, 0.2, 0.2) for v in range(8)]
    off[4] = gt  # view 5: exactly the target
    loc, cache, eps, prompt = _scripted_world(off, gt)
    rec = run_episodes(loc, cache, eps, prompt, OracleLabelledPolicy(AlwaysFirst()), SAT)[0]
    assert rec.views == [1, 2, 3, 4, 5, 6, 7] and rec.stop_reason == "limit"  # the actor's views
    assert [d.action for d in rec.decisions] == [2, 3, 4, 5, 6, 7]
    for j, d in enumerate(rec.decisions):
        unseen = d.available & ~d.observed
        assert torch.equal(~torch.isnan(d.view_gain), unseen)
        # the gain of the view taken is what the answer's IoU then did
        assert float(d.view_gain[d.action - 1]) == pytest.approx(rec.ious[j + 1] - rec.ious[j], abs=1e-5)
    # at IoU 1.0 (above the oracle's stop IoU, where the oracle scores nothing) every view still
    # gets its gain: each loses
    after_target = rec.decisions[4]
    assert rec.ious[4] == pytest.approx(1.0)
    assert (after_target.view_gain[after_target.available & ~after_target.observed] < 0).all()


def test_privileged_context_only_for_privileged_policies():
    loc, cache, eps, prompt = random_world(num_scenes=1, episodes_per_scene=1)
    seen = []

    class Spy:
        def decide(self, ctx):
            seen.append(ctx.privileged)
            return torch.zeros(len(ctx.episodes), dtype=torch.long)

    run_episodes(loc, cache, eps, prompt, Spy(), SAT)
    assert seen == [None]


def test_engine_rejects_an_observed_view():
    loc, cache, eps, prompt = random_world(num_scenes=1, episodes_per_scene=1)

    class Repeat:
        def decide(self, ctx):
            return torch.tensor([ctx.history[0][0]])

    with pytest.raises(ValueError, match="observed or unavailable"):
        run_episodes(loc, cache, eps, prompt, Repeat(), SAT)


class Fly:
    """Fly to ``views`` in order, then stop."""

    def __init__(self, views):
        self.views = views

    def decide(self, ctx):
        step = int(ctx.step[0])
        return torch.tensor([self.views[step - 1] if step <= len(self.views) else 0])


def _px(cxcywh):
    return (bx.cxcywh_to_xyxy(torch.tensor(cxcywh, dtype=torch.float32).double()) * SAT).tolist()


def test_same_object_answer_averages_the_decodes_and_leaves_a_look_alike_out():
    gt = (0.5, 0.5, 0.2, 0.2)
    left, right, look_alike = (0.52, 0.5, 0.2, 0.2), (0.48, 0.5, 0.2, 0.2), (0.8, 0.8, 0.1, 0.1)
    loc, cache, eps, prompt = _scripted_world([left, right, look_alike, left], gt)
    plain = run_episodes(loc, cache, eps, prompt, Fly([2, 3, 4]), SAT)[0]
    np.testing.assert_allclose(plain.boxes, [_px(b) for b in (left, right, look_alike, left)], rtol=1e-6)
    assert plain.decodes == [] and "decodes" not in plain.to_json()
    loc.answer_overlap = 0.3
    rec = run_episodes(loc, cache, eps, prompt, Fly([2, 3, 4]), SAT)[0]
    assert rec.decodes == plain.boxes and rec.to_json()["decodes"] == plain.boxes
    assert rec.boxes[0] == plain.boxes[0]  # one view: the decode itself
    # two decodes of the target, one either side: their mean is the target
    assert rec.boxes[1] == pytest.approx(_px(gt)) and rec.ious[1] == pytest.approx(1.0, abs=1e-6)
    assert rec.boxes[2] == pytest.approx(_px(look_alike))  # no earlier decode overlaps the look-alike
    # back on the target: the three target decodes, not the look-alike
    np.testing.assert_allclose(rec.boxes[3], (np.array(_px(left)) * 2 + _px(right)) / 3, rtol=1e-6)
    assert rec.ious[3] == pytest.approx(float(bx.iou(torch.tensor(rec.boxes[3]), torch.tensor(_px(gt)))))


def test_the_oracle_s_look_ahead_scores_the_same_object_answer():
    gt = (0.5, 0.5, 0.2, 0.2)
    left, right = (0.52, 0.5, 0.2, 0.2), (0.48, 0.5, 0.2, 0.2)
    loc, cache, eps, prompt = _scripted_world([left, right, left], gt)
    loc.answer_overlap = 0.3
    seen = []

    class Spy:
        privileged = True

        def decide(self, ctx):
            cand = torch.tensor([[2, 3]])
            seen.append(ctx.privileged.lookahead(cand, torch.ones_like(cand, dtype=torch.bool))[0].tolist())
            return torch.zeros(1, dtype=torch.long)

    run_episodes(loc, cache, eps, prompt, Spy(), SAT)
    # view 2's decode alone scores IoU(right, gt); with the first decode it answers the target itself
    assert seen[0][0] == pytest.approx(1.0, abs=1e-6)
    assert seen[0][1] == pytest.approx(float(bx.iou(torch.tensor(_px(left)), torch.tensor(_px(gt)))))
