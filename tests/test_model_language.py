"""The CLIP text tower alone, against open_clip's full model, and the on-disk embedding cache."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


TINY_CLIP = {
    "embed_dim": 1024,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16, "head_width": 32},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
    "custom_text": True,
}


@pytest.fixture(scope="module")
def clip_files(tmp_path_factory):
    """A small random-initialised open_clip model, saved to disk as open_clip saves weights."""
    import open_clip

    d = tmp_path_factory.mktemp("clip")
    cfg_path = d / "fp3-test-clip.json"
    cfg_path.write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(cfg_path)
    torch.manual_seed(0)
    model = open_clip.create_model("fp3-test-clip").eval()
    weights = d / "open_clip_pytorch_model.bin"
    torch.save(model.state_dict(), weights)
    return cfg_path, weights, model


def test_text_tower_equals_open_clip_encode_text(clip_files):
    import open_clip

    from fp3.model.language import TextEncoder

    cfg_path, weights, model = clip_files
    enc = TextEncoder("fp3-test-clip", None, weights=weights, config_file=cfg_path)
    texts = ["stand up the cup.", "put the banana in the bowl"]
    got = enc.encode(texts)
    with torch.no_grad():
        want = model.encode_text(open_clip.get_tokenizer("fp3-test-clip")(texts)).numpy()
    assert got.shape == (2, 1024)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
    assert not np.allclose(np.linalg.norm(got, axis=1), 1.0)  # not normalised, as released


def test_cache_computes_each_string_once(tmp_path, clip_files):
    from fp3.model.language import EmbeddingCache

    cfg_path, weights, _ = clip_files
    cache = EmbeddingCache(
        tmp_path / "lang", model_name="fp3-test-clip", pretrained=None, weights=weights, config_file=cfg_path
    )
    a = cache.get("open the drawer")
    b = cache.get("open the drawer")
    c = cache.get("close the drawer")
    assert cache.computed == 2
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # a fresh cache on the same folder needs no encoder at all
    warm = EmbeddingCache(
        tmp_path / "lang", model_name="fp3-test-clip", pretrained=None, weights=tmp_path / "absent.bin"
    )
    assert np.array_equal(warm.get("open the drawer"), a) and warm.computed == 0


def test_missing_weights_say_what_to_do(tmp_path):
    from fp3.model.language import LanguageModelError, TextEncoder, find_weights

    with pytest.raises(LanguageModelError, match="clip-weights"):
        find_weights("EVA02-E-14-plus", "laion2b_s9b_b144k", cache_dir=tmp_path)
    with pytest.raises(LanguageModelError, match="no such file"):
        TextEncoder("EVA02-E-14-plus", "laion2b_s9b_b144k", weights=tmp_path / "nope.bin")


def test_zero_embedding_is_the_networks_width_and_ignores_the_text():
    from fp3.data.convert import load_text_encoder
    from fp3.model.config import get_config
    from fp3.model.language import zero_embedding

    encode = load_text_encoder("fp3.model.language:zero_embedding")
    assert encode is zero_embedding
    for text in ("put the paper ball into the bin", ""):
        e = encode(text)
        assert e.shape == (get_config("large").lang_dim,) and e.dtype == np.float32 and not e.any()
