import pytest
import torch

from activegeo.geometry.boxes import cxcywh_to_xyxy
from activegeo.models.augment import augment_batch, dihedral_boxes, dihedral_images


def _painted(box_cxcywh, s=40):
    """(1, 1, s, s) image with the box's pixels set to 1."""
    x0, y0, x1, y1 = (cxcywh_to_xyxy(box_cxcywh) * s).round().long().tolist()
    img = torch.zeros(1, 1, s, s)
    img[..., y0:y1, x0:x1] = 1.0
    return img


def _box_of(img):
    ys, xs = img[0, 0].nonzero(as_tuple=True)
    s = img.shape[-1]
    x0, x1, y0, y1 = xs.min().item(), xs.max().item() + 1, ys.min().item(), ys.max().item() + 1
    return torch.tensor([(x0 + x1) / 2 / s, (y0 + y1) / 2 / s, (x1 - x0) / s, (y1 - y0) / s])


@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("flip", [False, True])
def test_boxes_follow_the_image(k, flip):
    box = torch.tensor([0.25, 0.15, 0.2, 0.1])  # off-centre, not square
    img = _painted(box)
    moved = dihedral_images(img, k, flip)
    assert torch.allclose(dihedral_boxes(box, k, flip), _box_of(moved), atol=1e-6)


def test_quarter_turn_is_clockwise():
    # something at the top (north) moves to the right (east) after one clockwise turn
    top = torch.tensor([0.5, 0.1, 0.2, 0.1])
    assert dihedral_boxes(top, 1, False).tolist() == pytest.approx([0.9, 0.5, 0.1, 0.2])


def test_augment_batch_applies_per_sample_transforms():
    g = torch.Generator().manual_seed(0)
    boxes = torch.tensor([[0.25, 0.15, 0.2, 0.1]]).repeat(16, 1)
    images = torch.cat([_painted(b) for b in boxes]).expand(-1, 3, -1, -1)
    out, ob, texts, ks, flips = augment_batch(images, boxes, g, texts=["the red tower north of the white tank"] * 16)
    assert len({(int(k), bool(f)) for k, f in zip(ks, flips, strict=True)}) > 3
    for i in range(16):
        assert torch.allclose(ob[i], _box_of(out[i:i + 1, :1]), atol=1e-6)
        assert torch.equal(out[i], dihedral_images(images[i:i + 1], int(ks[i]), bool(flips[i]))[0])
    turned = [t for t, k, f in zip(texts, ks, flips, strict=True) if int(k) == 1 and not f]
    assert turned and all("east of" in t for t in turned)
    mirrored = [t for t, k, f in zip(texts, ks, flips, strict=True) if int(k) == 1 and f]
    assert mirrored and all("west of" in t for t in mirrored)
