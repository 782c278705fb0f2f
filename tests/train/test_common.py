import dataclasses
import random

import numpy as np
import pytest
import torch

from activegeo.train.common import (
    check_finite,
    input_identity,
    load_training_state,
    run_key,
    save_training_state,
    warmup_cosine,
)
from activegeo.train.localizer import preset
from activegeo.utils.errors import UserError


def test_warmup_cosine_shape():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = warmup_cosine(opt, warmup=4, total=20, min_ratio=0.0)
    lrs = []
    for _ in range(20):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(0.25) and lrs[3] == pytest.approx(1.0)
    assert lrs[-1] < 0.05 and all(a >= b for a, b in zip(lrs[3:], lrs[4:], strict=False))


def test_training_state_round_trip_restores_rng(tmp_path):
    p = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.AdamW([p], lr=0.1)
    p.grad = torch.ones(3)
    opt.step()
    save_training_state(tmp_path, 7, opt, None, extra={"best": 0.5})
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    opt2 = torch.optim.AdamW([torch.nn.Parameter(torch.ones(3))], lr=0.1)
    step, extra = load_training_state(tmp_path, opt2, None)
    assert step == 7 and extra == {"best": 0.5}
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])


def test_truncated_state_is_a_user_error(tmp_path):
    (tmp_path / "train_state.pt").write_bytes(b"PK\x03\x04garbage")
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    with pytest.raises(UserError, match="cannot read training state"):
        load_training_state(tmp_path, opt, None)


def test_non_finite_loss_names_the_step(tmp_path):
    check_finite(torch.tensor(1.0), 3, tmp_path)
    with pytest.raises(UserError, match="at step 12"):
        check_finite(torch.tensor(float("nan")), 12, tmp_path)


def test_a_switch_added_later_stays_out_of_the_key_at_its_default():
    plain = preset("tiny", "multiview")
    assert "mv_gate" not in run_key(plain)["settings"]  # runs made before the gate stay valid
    gated = run_key(dataclasses.replace(plain, mv_gate=True))
    assert gated["settings"]["mv_gate"] is True and gated["key"] != run_key(plain)["key"]


def test_an_input_path_that_does_not_exist_or_holds_nothing_known_is_named(tmp_path):
    with pytest.raises(UserError, match="does not exist") as missing:
        input_identity(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(missing.value)
    (tmp_path / "stray").mkdir()
    with pytest.raises(UserError, match="neither a dataset, a training run nor an oracle run"):
        input_identity(tmp_path / "stray")
