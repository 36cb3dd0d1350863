import numpy as np
import pytest

from icwm.tokenizers import BinningTokenizer, TokenizerDecodeError, load_tokenizer


@pytest.fixture(scope="module")
def binning(train_chunks):
    return BinningTokenizer.fit(train_chunks, n_bins=256)


def test_one_id_per_value_and_half_bin_error(binning, test_chunks):
    norm = binning.normalizer
    for chunk in test_chunks[:100]:
        ids = binning.encode(chunk)
        assert len(ids) == 35 and min(ids) >= 0 and max(ids) < 256
        decoded = binning.decode(ids, strict=True)
        y, y_hat = norm.normalize(chunk), norm.normalize(decoded)
        assert np.abs(y_hat - y)[:, :6].max() <= 1.0 / 256 + 1e-12
        assert np.array_equal(decoded[:, 6], chunk[:, 6])


def test_bins_cover_the_range_in_order(binning):
    y = np.linspace(-1, 1, 35).reshape(5, 7)
    ids = binning._encode_normalized(y)
    assert ids[0] == 0 and ids[-1] == 255 and ids == sorted(ids)


def test_relaxed_and_strict_decode(binning, test_chunks):
    tok = BinningTokenizer.fit(test_chunks)
    ids = tok.encode(test_chunks[0])
    assert tok.decode(ids[:30]).shape == (5, 7)
    assert tok.decode_failures == 1 and tok.decode_calls == 1
    with pytest.raises(TokenizerDecodeError, match="30 values, expected T\\*D = 35"):
        tok.decode(ids[:30], strict=True)
    with pytest.raises(ValueError, match=r"0\.\.255"):
        tok.decode([256])


def test_save_load(binning, test_chunks, tmp_path):
    binning.save(tmp_path / "b")
    loaded = load_tokenizer(tmp_path / "b")
    assert isinstance(loaded, BinningTokenizer)
    assert loaded.batch_encode(test_chunks) == binning.batch_encode(test_chunks)
