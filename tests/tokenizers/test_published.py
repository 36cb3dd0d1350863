"""A directory in the layout of the published universal FAST processor (which cannot be
downloaded here): processor_config.json with scale / vocab_size / min_token, time_horizon
and action_dim left null, and a byte-level BPE tokenizer.json. Written by the test."""

import json

import numpy as np
import pytest
from scipy.fft import dct
from tokenizers import ByteLevelBPETokenizer, Tokenizer

from icwm.tokenizers import FastTokenizer, load_tokenizer

T, D, SCALE, MIN_TOKEN = 5, 7, 10.0, -354


def reference_text(chunk: np.ndarray) -> str:
    """The published recipe, written out independently of icwm's code."""
    ints = np.around(dct(chunk, axis=0, norm="ortho") * SCALE).astype(int).flatten()
    return "".join(map(chr, np.maximum(ints - MIN_TOKEN, 0)))


@pytest.fixture(scope="module")
def published_dir(tmp_path_factory, train_chunks):
    from icwm.tokenizers import QuantileNormalizer

    normalized = QuantileNormalizer.fit(train_chunks).normalize(train_chunks)
    bpe = ByteLevelBPETokenizer()
    bpe.train_from_iterator(
        [reference_text(c) for c in normalized],
        vocab_size=600,
        min_frequency=2,
        show_progress=False,
    )
    path = tmp_path_factory.mktemp("fast_published")
    bpe.save(str(path / "tokenizer.json"))
    config = {
        "action_dim": None,
        "auto_map": {"AutoProcessor": "processing_action_tokenizer.UniversalActionProcessor"},
        "min_token": MIN_TOKEN,
        "processor_class": "UniversalActionProcessor",
        "scale": SCALE,
        "time_horizon": None,
        "vocab_size": 600,
    }
    (path / "processor_config.json").write_text(json.dumps(config))
    return path, normalized


def test_needs_horizon_and_dim_when_config_leaves_them_null(published_dir):
    path, _ = published_dir
    with pytest.raises(ValueError, match="time_horizon/action_dim"):
        load_tokenizer(path)


def test_loads_and_matches_the_reference_recipe(published_dir):
    path, normalized = published_dir
    tok = load_tokenizer(path, time_horizon=T, action_dim=D)
    assert isinstance(tok, FastTokenizer)
    assert tok.normalizer is None and tok.min_token == MIN_TOKEN and tok.vocab_size == 600
    reference_bpe = Tokenizer.from_file(str(path / "tokenizer.json"))
    for chunk in normalized[::50]:
        ids = tok.encode(chunk)
        assert ids == reference_bpe.encode(reference_text(chunk)).ids
        err = np.abs(tok.decode(ids, strict=True) - chunk)
        assert err.max() <= 0.5 * np.sqrt(T) / SCALE + 1e-9


def test_older_preprocessor_config_name_also_loads(published_dir, tmp_path):
    path, normalized = published_dir
    config = json.loads((path / "processor_config.json").read_text())
    config.update(time_horizon=T, action_dim=D)
    (tmp_path / "preprocessor_config.json").write_text(json.dumps(config))
    (tmp_path / "tokenizer.json").write_bytes((path / "tokenizer.json").read_bytes())
    tok = load_tokenizer(tmp_path)
    assert tok.decode(tok.encode(normalized[0]), strict=True).shape == (T, D)


def test_missing_pieces_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="processor_config.json"):
        load_tokenizer(tmp_path)
    (tmp_path / "processor_config.json").write_text(
        json.dumps({"scale": 10, "min_token": 0, "time_horizon": 5, "action_dim": 7})
    )
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        load_tokenizer(tmp_path)
    (tmp_path / "processor_config.json").write_text(json.dumps({"kind": "vq"}))
    with pytest.raises(ValueError, match=r"unknown tokenizer kind 'vq'.*binning"):
        load_tokenizer(tmp_path)
