import json

import pytest
import torch
import torch.nn.functional as F

from activegeo.policy import ActionPolicy, PolicyConfig, sft_loss
from activegeo.utils.errors import UserError

M, D = 10, 7


def _inputs(B=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(B, D, generator=g)
    observed = torch.rand(B, M, generator=g) < 0.3
    available = torch.rand(B, M, generator=g) < 0.8
    available[:, 0] = True
    observed[:, 0] = False  # at least one selectable view per row
    return state, observed, available


def _policy(**kw):
    torch.manual_seed(0)
    return ActionPolicy(PolicyConfig(state_dim=D, num_views=M, hidden=32, history_dim=8, **kw))


def test_joint_distribution_is_normalized_and_masked():
    pi = _policy()
    state, observed, available = _inputs()
    logp = pi.joint_log_probs(state, observed, available)
    torch.testing.assert_close(logp.logsumexp(-1), torch.zeros(len(state)), atol=1e-5, rtol=0)
    blocked = observed | ~available
    assert torch.isinf(logp[:, 1:][blocked]).all()
    stop_logit, view = pi.logits(state, observed, available)
    torch.testing.assert_close(logp[:, 0], F.logsigmoid(stop_logit))
    cont = F.logsigmoid(-stop_logit)[:, None] + F.log_softmax(view, -1)
    torch.testing.assert_close(logp[:, 1:][~blocked], cont[~blocked])


def test_masked_views_are_never_chosen():
    pi = _policy()
    state, observed, available = _inputs(B=256)
    with torch.no_grad():
        pi.stop_head.bias.fill_(-5.0)  # mostly Continue, so views are really picked
    g = torch.Generator().manual_seed(3)
    blocked = torch.cat([torch.zeros(256, 1, dtype=torch.bool), observed | ~available], 1)
    for greedy in (True, False):
        for _ in range(20):
            out = pi.evaluate(state, observed, available, greedy=greedy, generator=g)
            assert not blocked.gather(1, out.actions[:, None]).any()
            assert (out.actions > 0).float().mean() > 0.5


def test_greedy_rule_and_rescoring_agree_with_sampling():
    pi = _policy()
    state, observed, available = _inputs()
    out = pi.evaluate(state, observed, available, greedy=True)
    p_stop = torch.sigmoid(out.stop_logit)
    assert ((out.actions == 0) == (p_stop >= 0.5)).all()
    cont = out.actions > 0
    torch.testing.assert_close(out.actions[cont] - 1, out.view_logits[cont].argmax(-1))
    sampled = pi.evaluate(state, observed, available, generator=torch.Generator().manual_seed(0))
    rescored = pi.evaluate(state, observed, available, actions=sampled.actions)
    torch.testing.assert_close(rescored.log_prob, sampled.log_prob)
    assert (rescored.actions == sampled.actions).all()


def test_row_without_selectable_view_must_stop():
    pi = _policy()
    state, observed, available = _inputs(B=2)
    available[1] = False
    out = pi.evaluate(state, observed, available, generator=torch.Generator().manual_seed(0))
    assert out.actions[1] == 0 and out.log_prob[1] == 0


def test_history_ablation_keeps_the_mask_only():
    pi = _policy(use_history=False)
    state, observed, available = _inputs(B=4)
    other = observed.clone()
    other[:, 1] = ~other[:, 1]
    _, a = pi.logits(state, observed, available)
    _, b = pi.logits(state, other, available)
    both = ~torch.isinf(a) & ~torch.isinf(b)
    torch.testing.assert_close(a[both], b[both])
    with_history = _policy()
    _, a = with_history.logits(state, observed, available)
    _, b = with_history.logits(state, other, available)
    both = ~torch.isinf(a) & ~torch.isinf(b)
    assert not torch.allclose(a[both], b[both])


def test_sft_loss_is_bce_plus_masked_ce():
    pi = _policy()
    state, observed, available = _inputs(B=6)
    actions = torch.tensor([0, 1, 0, 1, 1, 0])
    loss, parts = sft_loss(pi, state, observed, available, actions)
    stop_logit, view = pi.logits(state, observed, available)
    bce = F.binary_cross_entropy_with_logits(stop_logit, (actions == 0).float())
    ce = F.cross_entropy(view[actions > 0], actions[actions > 0] - 1)
    torch.testing.assert_close(loss, bce + ce)
    assert parts["bce"] == pytest.approx(float(bce.detach()))
    loss.backward()
    assert pi.view_head.weight.grad.abs().sum() > 0


def test_sft_continue_weight_weighs_the_continue_decisions_in_the_bce():
    pi = _policy()
    state, observed, available = _inputs(B=6)
    actions = torch.tensor([0, 1, 0, 2, 0, 0])  # 4 Stop, 2 Continue
    loss, parts = sft_loss(pi, state, observed, available, actions, continue_weight=2.0)
    stop_logit, _ = pi.logits(state, observed, available)
    per = F.binary_cross_entropy_with_logits(stop_logit, (actions == 0).float(), reduction="none").detach()
    expected = (per[actions == 0].sum() + 2.0 * per[actions > 0].sum()) / (4 + 2 * 2.0)
    assert parts["bce"] == pytest.approx(float(expected))
    assert sft_loss(pi, state, observed, available, actions, continue_weight=1.0)[1]["bce"] == pytest.approx(
        float(per.mean()))


def test_sft_view_gain_target_regresses_every_scored_view_onto_gain_over_tau():
    pi = _policy()
    state, observed, available = _inputs(B=4)
    actions = torch.tensor([0, 1, 0, 2])
    view = pi.logits(state, observed, available)[1].detach()
    gain = torch.full(view.shape, float("nan"))
    selectable = torch.isfinite(view)
    # two scored views in rows 0 and 3, none in rows 1 and 2 (their view term is absent)
    rows_cols = [(r, int(selectable[r].nonzero()[k])) for r in (0, 3) for k in (0, 1)]
    for (r, c), g in zip(rows_cols, (0.02, -0.01, 0.005, 0.0), strict=True):
        gain[r, c] = g
    loss, parts = sft_loss(pi, state, observed, available, actions, view_gain=gain, view_tau=0.01)
    expected = sum((float(view[r, c]) - g / 0.01) ** 2 for (r, c), g in
                   zip(rows_cols, (0.02, -0.01, 0.005, 0.0), strict=True)) / 4
    assert parts["ce"] == pytest.approx(expected, rel=1e-5)
    stop_logit, _ = pi.logits(state, observed, available)
    bce = F.binary_cross_entropy_with_logits(stop_logit, (actions == 0).float())
    assert parts["bce"] == pytest.approx(float(bce.detach()))
    loss.backward()
    assert pi.view_head.weight.grad.abs().sum() > 0
    # a batch with nothing scored has no view term
    none = torch.full(view.shape, float("nan"))
    assert sft_loss(pi, state, observed, available, actions, view_gain=none)[1]["ce"] == 0.0


def test_save_load_roundtrip_and_bad_config(tmp_path):
    pi = _policy(use_history=False)
    pi.save(tmp_path / "run")
    back = ActionPolicy.load(tmp_path / "run")
    assert back.cfg == pi.cfg
    state, observed, available = _inputs()
    torch.testing.assert_close(
        back.joint_log_probs(state, observed, available), pi.joint_log_probs(state, observed, available)
    )
    weights = tmp_path / "run" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8])
    with pytest.raises(UserError, match=r"model\.safetensors"):
        ActionPolicy.load(tmp_path / "run")
    (tmp_path / "run" / "config.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(UserError, match=r"config\.json"):
        ActionPolicy.load(tmp_path / "run")


def test_default_size_is_small():
    pi = ActionPolicy(PolicyConfig(state_dim=261))
    n = sum(p.numel() for p in pi.parameters())
    assert 50_000 < n < 800_000


# --- the initial view's frame (ours) -----------------------------------------------------
RINGS, AZ = 2, 5  # a 10-viewpoint grid: ids 1..5 on ring 1, 6..10 on ring 2


def _initial_frame_policy(**kw):
    return _policy(view_frame="initial", azimuths=AZ, **kw)


def test_initial_frame_slots_turn_by_the_initial_azimuth():
    pi = _initial_frame_policy()
    # hand-worked: initial view 4 = (ring 1, azimuth 3); slot (ring r, d) shows azimuth (3 + d) % 5
    frame = pi.frame_ids(torch.tensor([4, 1, 10]), 3)
    assert frame[0].tolist() == [3, 4, 0, 1, 2, 8, 9, 5, 6, 7]
    assert frame[1].tolist() == list(range(M))  # azimuth 0: the grid as it is
    assert frame[2].tolist() == [4, 0, 1, 2, 3, 9, 5, 6, 7, 8]  # view 10 = (ring 2, azimuth 4)
    assert _policy().frame_ids(torch.tensor([4]), 1) is None


def _turned(mask: torch.Tensor, steps: int) -> torch.Tensor:
    """The same episodes seen with every viewpoint ``steps`` azimuths further clockwise."""
    return mask.reshape(len(mask), RINGS, AZ).roll(steps, dims=2).reshape(len(mask), M)


def test_initial_frame_is_equivariant_to_turning_the_grid():
    pi = _initial_frame_policy()
    state, observed, available = _inputs(B=8)
    initial = torch.randint(1, M + 1, (8,), generator=torch.Generator().manual_seed(1))
    stop, view = pi.logits(state, observed, available, initial)
    ring, k = (initial - 1) // AZ, (initial - 1) % AZ
    turned = ring * AZ + (k + 2) % AZ + 1
    stop2, view2 = pi.logits(state, _turned(observed, 2), _turned(available, 2), turned)
    torch.testing.assert_close(stop2, stop)
    torch.testing.assert_close(view2, _turned(view, 2))
    # the absolute frame has no such symmetry
    absolute = _policy()
    _, a = absolute.logits(state, observed, available)
    _, b = absolute.logits(state, _turned(observed, 2), _turned(available, 2))
    both = torch.isfinite(b) & torch.isfinite(_turned(a, 2))
    assert not torch.allclose(b[both], _turned(a, 2)[both])


def test_initial_frame_needs_the_initial_view_and_whole_rings():
    pi = _initial_frame_policy()
    state, observed, available = _inputs(B=3)
    with pytest.raises(ValueError, match="initial view id"):
        pi.logits(state, observed, available)
    with pytest.raises(ValueError, match="whole rings"):
        _policy(view_frame="initial", azimuths=3)
    with pytest.raises(ValueError, match="view_frame"):
        _policy(view_frame="relative")


def test_initial_frame_roundtrip_and_old_configs_load_absolute(tmp_path):
    pi = _initial_frame_policy()
    pi.save(tmp_path / "run")
    back = ActionPolicy.load(tmp_path / "run")
    assert back.cfg == pi.cfg and back.cfg.view_frame == "initial"
    state, observed, available = _inputs()
    initial = torch.randint(1, M + 1, (len(state),), generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(back.joint_log_probs(state, observed, available, initial),
                               pi.joint_log_probs(state, observed, available, initial))
    # a checkpoint written before the frame existed has no view_frame: it is the absolute one
    config = tmp_path / "run" / "config.json"
    meta = json.loads(config.read_text())
    meta["config"] = {k: v for k, v in meta["config"].items() if k not in ("view_frame", "azimuths")}
    config.write_text(json.dumps(meta))
    assert ActionPolicy.load(tmp_path / "run").cfg.view_frame == "absolute"


def test_sft_gain_target_in_the_initial_frame_learns_a_relative_slot():
    """Every episode's best next view is one azimuth step clockwise of its initial view: in the
    initial frame that is one slot, learnt for every initial view at once."""
    torch.manual_seed(0)
    B = 64
    initial = torch.arange(B) % M + 1
    observed = torch.zeros(B, M, dtype=torch.bool)
    observed[torch.arange(B), initial - 1] = True
    available = torch.ones(B, M, dtype=torch.bool)
    state = torch.zeros(B, D)
    ring, k = (initial - 1) // AZ, (initial - 1) % AZ
    best = ring * AZ + (k + 1) % AZ  # 0-based
    gain = torch.full((B, M), 0.0)
    gain[torch.arange(B), best] = 0.05
    gain[observed] = float("nan")
    actions = best + 1
    pi = _initial_frame_policy()
    opt = torch.optim.Adam(pi.parameters(), lr=1e-2)
    losses = []
    for _ in range(150):
        loss, _ = sft_loss(pi, state, observed, available, actions, view_gain=gain, initial=initial)
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert losses[-1] < 0.1 * losses[0]
    out = pi.evaluate(state, observed, available, initial, greedy=True)
    assert (out.view_logits.argmax(1) == best).all()


def test_gain_stop_target_stops_where_the_expected_best_gain_is_below_the_cost():
    pi = _policy()
    state, observed, available = _inputs(B=6)
    actions = torch.zeros(6, dtype=torch.long)  # the oracle's labels are not used
    gain = torch.zeros(6, M)
    view = pi.logits(state, observed, available)[1].detach()
    best_gain = 0.01 * view.amax(1)  # the view head's expected gain of its best view, tau = 0.01
    cost = float(best_gain.median())
    loss, parts = sft_loss(pi, state, observed, available, actions, view_gain=gain, view_tau=0.01,
                           stop_cost=cost)
    stop_logit, _ = pi.logits(state, observed, available)
    expected = F.binary_cross_entropy_with_logits(stop_logit, (best_gain <= cost).float())
    assert parts["bce"] == pytest.approx(float(expected), rel=1e-5)
    assert 0 < int((best_gain <= cost).sum()) < 6  # both labels occur: the target follows the gains
    with pytest.raises(ValueError, match="needs view_gain"):
        sft_loss(pi, state, observed, available, actions, stop_cost=cost)
