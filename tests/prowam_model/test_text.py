"""Tokenizers and text encoders: label-prefix and SS-DTPE count the same M tokens; nothing is downloaded."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from prowam_model.text import TextError, load_text_encoder, load_tokenizer, text_encoder_for

TASK = "pick up the red cube and place it on the blue plate"


def test_minilm_features_match_its_token_count() -> None:
    enc = load_text_encoder("minilm")
    tokens = load_tokenizer("minilm").tokens(TASK)
    f = enc.encode(TASK)
    assert f.tokens == tokens and f.features.shape == (len(tokens), enc.dim) and enc.dim == 384
    assert enc.encode(TASK) is f  # cached
    other = enc.encode("pick up the blue cube and place it on the red plate").features
    assert not torch.allclose(other, f.features)  # contextual features, not a lookup of the words


def test_learned_encoder_keeps_a_run_vocabulary() -> None:
    enc = text_encoder_for({"text_encoder": "learned", "text_vocab": {"up": 0, "pick": 1}})
    assert enc.learned
    ids = enc.encode("pick up the cube").features[:, 0].tolist()
    assert ids == [1.0, 0.0, 2.0, 3.0]  # the run's rows for its words, new rows after them
    assert load_tokenizer("words").tokens("Pick up, the cube.") == ["pick", "up", ",", "the", "cube", "."]


def test_unknown_sources_are_refused(tmp_path: Path) -> None:
    with pytest.raises(TextError, match="not 'minilm', 'words' or a directory with tokenizer.json"):
        load_tokenizer(str(tmp_path))
    with pytest.raises(TextError, match="not 'minilm', 'learned' or a local model directory"):
        load_text_encoder(str(tmp_path))
