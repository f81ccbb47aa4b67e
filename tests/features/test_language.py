from __future__ import annotations

import pytest
import torch

from dnact_rl.config import make_config
from dnact_rl.features import FeatureModelUnavailable
from dnact_rl.features.language import SentenceEncoder, make_language_encoder


@pytest.fixture(scope="module")
def minilm():
    return make_language_encoder(make_config("tiny"))


def test_minilm_gives_normalised_384d_embeddings(minilm):
    e = minilm(["pick up the red block", "open the top drawer", "slide the block to the blue target"])
    assert e.shape == (3, 384) and e.dtype == torch.float32
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(3), atol=1e-5, rtol=0)


def test_minilm_paraphrases_are_closer_than_unrelated(minilm):
    a, b, c, d = minilm(["pick up the red block", "grab the red cube", "close the jar lid", "turn on the water tap"])
    assert a @ b > a @ c + 0.2
    assert a @ b > a @ d + 0.2
    assert (a @ b) > 0.5


def test_minilm_matches_sentence_transformers_pooling(minilm):
    """Mean pooling over the attention mask + L2 norm: padding in a batch must not change an embedding."""
    alone = minilm._encode(["stack two cups"])
    padded = minilm._encode(["stack two cups", "put the small green block into the top drawer of the cabinet"])
    torch.testing.assert_close(alone[0], padded[0], atol=1e-5, rtol=1e-5)


def test_memo_reuses_instructions(minilm):
    texts = ["memo test sentence one", "memo test sentence two"]
    first = minilm(texts)
    n = minilm.memo_len()
    again = minilm(texts + texts[:1])
    assert minilm.memo_len() == n
    torch.testing.assert_close(again[:2], first)
    torch.testing.assert_close(again[2], first[0])


def test_memo_is_bounded(bert_tokenizer):
    from transformers import BertConfig, BertModel

    model = BertModel(BertConfig(vocab_size=bert_tokenizer.vocab_size, hidden_size=16, num_hidden_layers=1,
                                 num_attention_heads=2, intermediate_size=32))
    enc = SentenceEncoder(model, bert_tokenizer, memo_size=3)
    enc([f"sentence {i}" for i in range(5)])
    assert enc.memo_len() == 3


def test_language_embed_dim_mismatch_is_reported():
    with pytest.raises(ValueError, match="features.language_embed_dim=64 .* output size 384"):
        make_language_encoder(make_config("tiny", **{"features.language_embed_dim": 64}))


def test_clip_text_encoder_code_path(bert_tokenizer):
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    torch.manual_seed(0)
    model = CLIPTextModelWithProjection(CLIPTextConfig(
        vocab_size=bert_tokenizer.vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        max_position_embeddings=32, projection_dim=24, eos_token_id=bert_tokenizer.sep_token_id,
        bos_token_id=bert_tokenizer.cls_token_id, pad_token_id=bert_tokenizer.pad_token_id))
    enc = SentenceEncoder(model, bert_tokenizer, pooling="clip", max_length=32, name="clip")
    e = enc(["open the drawer", "close the drawer"])
    assert enc.dim == 24 and e.shape == (2, 24)
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(2), atol=1e-5, rtol=0)
    assert not torch.allclose(e[0], e[1])


def test_clip_text_encoder_unavailable_names_the_field():
    cfg = make_config("tiny", **{"features.language_encoder": "clip", "features.language_model_path": "no-such-org/clip-text",
                                 "features.language_embed_dim": 512})
    with pytest.raises(FeatureModelUnavailable, match=r"no-such-org/clip-text.*features\.language_model_path="):
        make_language_encoder(cfg)


def test_encoder_rejects_a_bare_string(minilm):
    with pytest.raises(TypeError, match="list of strings"):
        minilm("pick up the block")
