"""The track head: an untrained head is the band-restricted match; a localizer carries it through
its checkpoint; the view tracks read later views through it."""

from __future__ import annotations

import pytest
import torch

from activegeo.geometry.pose_prior import ViewTracks
from activegeo.models.checkpoint import load_trained_localizer, save_localizer
from activegeo.models.track_head import TrackHead
from activegeo.utils.errors import UserError
from models.helpers import DUAL_REID, untrained_run


def test_an_untrained_head_is_the_band_restricted_match():
    head = TrackHead((2, 2), band_scale=4.0)
    logits, band = torch.tensor([[1.0, 2.0, 0.0, -1.0]]), torch.tensor([[0.0, -0.5, 0.0, -1.0]])
    torch.testing.assert_close(head(logits, band), torch.log_softmax(logits + 4.0 * band, -1))
    torch.testing.assert_close(head(logits), torch.log_softmax(logits, -1))  # no band: zeros
    cells = torch.softmax(torch.randn(1, 4, 3), -1)
    plain = ViewTracks(cells, 0.25, 4.0).log_prior(torch.tensor([1]), logits, band)
    learned = ViewTracks(cells, 0.25, 4.0, head).log_prior(torch.tensor([1]), logits, band)
    torch.testing.assert_close(learned, plain)


class CellThree(TrackHead):
    """A head that names cell 3 whatever the match says."""

    def forward(self, logits, band=None):
        return torch.log_softmax(torch.tensor([[0.0, 0.0, 0.0, 9.0]]).expand_as(logits), -1)


def test_the_view_tracks_follow_the_head_s_cell_not_the_match_s():
    cells = torch.eye(4)[None]  # 1 view: the track of its cell c is satellite cell c
    logits = torch.tensor([[5.0, 0.0, 0.0, 0.0]])  # the match names cell 0
    assert int(ViewTracks(cells, 1.0).log_prior(torch.tensor([1]), logits).argmax()) == 0
    with_head = ViewTracks(cells, 1.0, 1.0, CellThree((2, 2), 1.0))
    assert int(with_head.log_prior(torch.tensor([1]), logits).argmax()) == 3


def test_the_head_is_part_of_the_localizer_s_checkpoint(tiny_dataset, tmp_path):
    loc, tok, _ = load_trained_localizer(untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID))
    assert loc.track_head is None and "track_head" not in loc.config
    head = loc.enable_track_head(6.25, hidden=4)
    with torch.no_grad():
        head.net[-1].bias.fill_(0.5)
    save_localizer(tmp_path / "with-head", loc, tok)
    from activegeo.models.checkpoint import load_localizer

    again, _, _ = load_localizer(tmp_path / "with-head")
    assert again.config["track_head"] == {"band_scale": 6.25, "hidden": 4}
    assert again.track_head.grid == loc.view_grid
    assert float(again.track_head.net[-1].bias) == 0.5


def test_a_checkpoint_without_the_head_s_weights_is_refused(tiny_dataset, tmp_path):
    loc, tok, _ = load_trained_localizer(untrained_run(tiny_dataset, tmp_path / "loc", **DUAL_REID))
    save_localizer(tmp_path / "plain", loc, tok)
    from activegeo.models.checkpoint import CONFIG, load_localizer
    from activegeo.utils.io import atomic_write_json, read_json

    meta = read_json(tmp_path / "plain" / CONFIG)
    meta["config"]["track_head"] = {"band_scale": 6.25, "hidden": 4}  # claims a head its weights lack
    atomic_write_json(tmp_path / "plain" / CONFIG, meta)
    with pytest.raises(UserError, match="another architecture"):
        load_localizer(tmp_path / "plain")
