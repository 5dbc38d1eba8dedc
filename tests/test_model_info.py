"""Parameter counts per part (meta device) and the tokenizers."""

from __future__ import annotations

import pytest

from contextflow.model import get_config
from contextflow.model.info import main, param_counts
from contextflow.model.text import ByteTokenizer, make_tokenizer, tokenize


def test_paper_preset_is_near_the_papers_size():
    counts = param_counts(get_config("paper"))
    assert 1.85e9 < counts["total"] < 2.05e9
    assert counts["text embedding"] == 257_152 * 2048
    assert 0.40e9 < counts["vision encoder"] < 0.43e9  # SigLIP So400m/14 shapes
    assert 0.30e9 < counts["action expert"] < 0.32e9  # Gemma 300M shapes
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


def test_cli_prints_every_part(capsys):
    main(["--preset", "cpu"])
    out = capsys.readouterr().out
    for part in ("vision encoder", "image compressor", "context expert", "action expert", "total"):
        assert part in out


def test_cpu_preset_is_small():
    assert param_counts(get_config("cpu"))["total"] < 5e6


def test_byte_tokenizer_pads_and_truncates():
    ids, mask = tokenize(ByteTokenizer(), ["hi", "x" * 100], 48)
    assert ids.shape == (2, 48) and mask[0].sum() == 3 and mask[1].all()
    assert ids[0, 1] != ids[0, 2]


def test_sentencepiece_model_missing_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="SentencePiece model not found"):
        make_tokenizer(str(tmp_path / "tok.model"), 257_152)


def test_config_json_round_trip():
    from contextflow.model import ModelConfig
    c = get_config("tiny", attention="demo_obs_joint", head="diffusion")
    assert ModelConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="attention"):
        get_config("tiny", attention="causal")
