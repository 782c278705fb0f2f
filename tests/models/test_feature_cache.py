import pytest
import torch

from activegeo.models.feature_cache import FeatureCache, images_to_tensor
from activegeo.utils.errors import UserError

from .helpers import MemoryReader, random_prompt, tiny_localizer


def test_cached_and_uncached_paths_agree(tmp_path):
    loc = tiny_localizer()
    loc.train()
    reader = MemoryReader(["a", "b"], num_views=5, unavailable={"b": [2]})
    cache = FeatureCache(loc, reader, "cpu", disk_dir=tmp_path, batch_size=3)
    feats = cache.get_many(["a", "b"])
    assert loc.uav_encoder.training  # mode restored
    fb = feats[1]
    assert fb.available.tolist() == [True, False, True, True, True]
    assert torch.all(fb.views[1] == 0) and fb.views.shape == (5, 16, 32) and fb.sat.shape == (36, 32)
    with torch.no_grad():
        direct_views = loc.encode_views(images_to_tensor(list(reader.views["b"]), "cpu"))
        direct_sat = loc.encode_satellite(images_to_tensor([reader.sat["b"]], "cpu"))
        assert torch.allclose(fb.views[fb.available], direct_views[fb.available], atol=1e-5)
        prompt = random_prompt(4)
        tokens, pad = loc.encode_prompt(prompt)
        q = loc.init_query(tokens, pad, fb.views[[0, 2, 3, 4]])
        cached = loc.decode(loc.update_query(q, pad, fb.views[[4, 3, 2, 0]]), pad, fb.sat[None])
        q2 = loc.init_query(tokens, pad, direct_views[[0, 2, 3, 4]])
        fresh = loc.decode(loc.update_query(q2, pad, direct_views[[4, 3, 2, 0]]), pad, direct_sat)
    for k in cached:
        assert torch.allclose(cached[k], fresh[k], atol=1e-5)
    # a second cache reads the disk files instead of the images
    loads = reader.loads
    again = FeatureCache(loc, reader, "cpu", disk_dir=tmp_path).get("b")
    assert reader.loads == loads
    assert torch.equal(again.views, fb.views) and torch.equal(again.available, fb.available)
    assert cache.get("a") is feats[0] and len(cache) == 2


def test_disk_entries_are_keyed_by_encoder_weights(tmp_path):
    loc = tiny_localizer()
    reader = MemoryReader(["a"], num_views=3)
    first = FeatureCache(loc, reader, "cpu", disk_dir=tmp_path).get("a")
    with torch.no_grad():
        loc.uav_encoder.proj.bias.add_(1.0)
    second = FeatureCache(loc, reader, "cpu", disk_dir=tmp_path).get("a")
    assert not torch.allclose(first.views, second.views)
    assert len(list(tmp_path.iterdir())) == 2


def test_corrupt_disk_entry_is_a_user_error(tmp_path):
    loc = tiny_localizer()
    reader = MemoryReader(["a"], num_views=3)
    cache = FeatureCache(loc, reader, "cpu", disk_dir=tmp_path)
    cache.get("a")
    path = cache.disk / "a.safetensors"
    path.write_bytes(path.read_bytes()[:50])
    with pytest.raises(UserError, match="a.safetensors"):
        FeatureCache(loc, reader, "cpu", disk_dir=tmp_path).get("a")


def test_memory_bound_evicts_least_recent_and_spills_to_disk(tmp_path):
    loc = tiny_localizer()
    reader = MemoryReader(["a", "b", "c"], num_views=3)
    cache = FeatureCache(loc, reader, "cpu", disk_dir=tmp_path, max_in_memory=2)
    a = cache.get("a")
    cache.get_many(["b", "c"])
    assert len(cache) == 2 and "a" not in cache._mem
    loads = reader.loads
    again = cache.get("a")  # read back from its file, not re-encoded
    assert reader.loads == loads
    assert torch.equal(again.views, a.views) and torch.equal(again.sat, a.sat)
    assert list(cache._mem) == ["c", "a"]
