import torch

from activegeo.models.reid import DualEncoder
from activegeo.train.sat_embeddings import SatelliteEmbeddingCache


def _encoder():
    torch.manual_seed(0)
    return DualEncoder(16, (8, 8, 16), 0, reid_e=8, reid_widths=(8, 8, 8), reid_extra_blocks=0)


def test_cached_embeddings_equal_fresh_ones_bit_for_bit_and_are_computed_once():
    enc = _encoder()
    images = torch.rand(5, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    keys = [("a", 0, False), ("b", 1, True), ("a", 0, False), ("c", 3, False), ("b", 2, False)]
    images[2] = images[0]  # the same key is the same image
    cache = SatelliteEmbeddingCache(enc)
    first = cache.get(keys[:2], images[:2])
    assert cache.computed == 2 and len(cache) == 2
    both = cache.get(keys, images)
    assert cache.computed == 4 and len(cache) == 4  # "a" twice in the batch, and "b" known: 2 new
    fresh = enc.reid_embeddings(images)
    assert torch.equal(both, fresh) and torch.equal(first, fresh[:2])
    # the same memory layout as the body's output: a Linear over it rounds the same way
    assert both.stride() == fresh.stride()
    torch.testing.assert_close(enc(images, reid_emb=both), enc(images), rtol=0, atol=0)
    cache.get(keys, images)
    assert cache.computed == 4


def test_a_full_cache_still_answers_but_keeps_nothing_new():
    enc = _encoder()
    images = torch.rand(3, 3, 32, 32, generator=torch.Generator().manual_seed(2))
    per_image = enc.reid_embeddings(images[:1]).float().nbytes
    cache = SatelliteEmbeddingCache(enc, max_bytes=per_image)
    out = cache.get(["x", "y", "z"], images)
    assert len(cache) == 1 and torch.equal(out, enc.reid_embeddings(images))
    cache.get(["y"], images[1:2])
    assert cache.computed == 4  # "y" was not kept


def test_the_base_step_with_the_cache_gives_the_losses_of_the_step_without(tiny_dataset):
    from activegeo.data.dataset import GeoDataset
    from activegeo.data.samples import TargetViewDataset
    from activegeo.models.localizer import build_localizer
    from activegeo.models.tokenizer import WordTokenizer
    from activegeo.train.common import DistContext
    from activegeo.train.localizer import _single_step, preset

    train = GeoDataset(tiny_dataset, "train")
    samples = TargetViewDataset(train)
    tok = WordTokenizer.build(t.text for t in train.targets if t.text)
    torch.manual_seed(0)
    loc = build_localizer(d=16, heads=2, ffn=32, num_queries=4, decoder_layers=1, uav_px=40, sat_px=48,
                          cnn_widths=[8, 8, 16], cnn_extra_blocks=0, image_backbone="dual", reid_dim=8,
                          reid_widths=[8, 8, 8], reid_extra_blocks=0, vocab_size=tok.vocab_size)
    cfg = preset("tiny")
    cache = SatelliteEmbeddingCache(loc.sat_encoder)
    for step in range(4):  # 4 training scenes x 8 transforms: later steps hit the cache
        losses = []
        for sat_cache in (None, cache):
            g = torch.Generator().manual_seed(step)
            losses.append(_single_step(cfg, loc, samples, tok, step, DistContext(), g, "bf16", sat_cache)["loss"])
        assert torch.equal(losses[0], losses[1])
    assert cache.computed < 4 * cfg.batch_size
