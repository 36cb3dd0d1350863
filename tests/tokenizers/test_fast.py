import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from icwm.tokenizers import (
    BinningTokenizer,
    FastTokenizer,
    TokenizerDecodeError,
    load_tokenizer,
)

T, D = 5, 7


def rounding_bound(scale: float) -> float:
    # Each rounded coefficient is off by <= 0.5/scale; the orthonormal inverse DCT gives
    # |err_t| = |sum_k e_k B[k, t]| <= max|e_k| * sum_k |B[k, t]| <= 0.5/scale * sqrt(T)
    # (Cauchy-Schwarz, since sum_k B[k, t]^2 = 1).
    return 0.5 * math.sqrt(T) / scale


def smooth_chunk(params: np.ndarray, gripper_closed: bool) -> np.ndarray:
    """[T, D] in normalised units: a line plus a half cosine per arm dim, clipped, and a
    binary gripper. params: [3, 6] in [-1, 1]."""
    s = np.linspace(0.0, 1.0, T)[:, None]
    start, end, bend = params
    arm = np.clip(start + (end - start) * s + 0.3 * bend * np.sin(np.pi * s), -1, 1)
    gripper = np.full((T, 1), 1.0 if gripper_closed else -1.0)
    return np.concatenate([arm, gripper], axis=1)


unit_floats = st.floats(-1.0, 1.0, allow_nan=False, width=64)


@settings(max_examples=150, deadline=None)
@given(params=arrays(np.float64, (3, 6), elements=unit_floats), closed=st.booleans())
def test_round_trip_error_bounded_on_smooth_chunks(fast_tok, params, closed):
    y = smooth_chunk(params, closed)
    raw = fast_tok.normalizer.denormalize(y)
    ids = fast_tok.encode(raw)
    decoded = fast_tok.decode(ids, strict=True)
    assert decoded.shape == (T, D)
    err_norm = np.abs(fast_tok.normalizer.normalize(decoded) - y)
    assert err_norm[:, :6].max() <= rounding_bound(fast_tok.scale) + 1e-9
    # raw units: the normalised bound times each dim's half-range
    err_raw = np.abs(decoded - raw)
    assert np.all(
        err_raw <= rounding_bound(fast_tok.scale) * fast_tok.normalizer.half_range() + 1e-9
    )
    assert np.array_equal(decoded[:, 6], raw[:, 6])  # the binary gripper is exact


@settings(max_examples=100, deadline=None)
@given(y=arrays(np.float64, (T, D), elements=unit_floats))
def test_any_chunk_in_range_round_trips_strictly(fast_tok, y):
    """Even rough chunks with coefficients never seen in fitting encode without unknown
    characters (the whole integer range is in the alphabet)."""
    y[:, 6] = np.sign(y[:, 6]) + (y[:, 6] == 0)
    raw = fast_tok.normalizer.denormalize(y)
    ids = fast_tok.encode(raw)
    assert 1 <= len(ids) <= fast_tok.max_ids_per_chunk
    decoded = fast_tok.decode(ids, strict=True)
    err = np.abs(fast_tok.normalizer.normalize(decoded) - y)[:, :6]
    assert err.max() <= rounding_bound(fast_tok.scale) + 1e-9


def test_coefficient_error_is_rounding_and_shrinks_with_scale(train_chunks, test_chunks):
    errors = {}
    for scale in (2.0, 10.0, 50.0):
        tok = FastTokenizer.fit(train_chunks, vocab_size=1024, scale=scale)
        y = tok.normalizer.normalize(test_chunks)
        rec = tok.normalizer.normalize(tok.batch_decode(tok.batch_encode(test_chunks), True))
        errors[scale] = np.abs(rec - y)[..., :6].max()
        assert errors[scale] <= rounding_bound(scale) + 1e-9
    assert errors[2.0] > errors[10.0] > errors[50.0]


def test_flatten_is_time_major_lowest_frequency_first(fast_tok):
    y = np.zeros((T, D))
    y[:, 3] = 0.5  # constant in time: only dim 3's DC coefficient is non-zero
    ints = fast_tok.chunk_to_coefficients(y)
    assert ints.shape == (T * D,)
    assert ints[3] == round(0.5 * math.sqrt(T) * fast_tok.scale)
    assert np.count_nonzero(ints) == 1
    y[:, 3] = np.cos(np.pi * (np.arange(T) + 0.5) / T)  # first cosine: frequency 1
    ints = fast_tok.chunk_to_coefficients(y)
    assert np.flatnonzero(ints).tolist() == [D + 3]


def test_smooth_chunks_need_fewer_tokens_than_binning(fast_tok, train_chunks, test_chunks):
    binning = BinningTokenizer.fit(train_chunks)
    fast_lengths = [len(ids) for ids in fast_tok.batch_encode(test_chunks)]
    bin_lengths = [len(ids) for ids in binning.batch_encode(test_chunks)]
    assert set(bin_lengths) == {T * D}
    assert max(fast_lengths) < T * D
    assert np.mean(fast_lengths) < 0.5 * T * D


def test_save_load_gives_identical_ids(fast_tok, test_chunks, tmp_path):
    path = tmp_path / "tok"
    fast_tok.save(path)
    fast_tok.save(path)  # overwriting an existing directory is fine
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tok"]  # no temp dirs left
    for loaded in (load_tokenizer(path), FastTokenizer.load(path)):
        assert isinstance(loaded, FastTokenizer)
        assert loaded.vocab_size == fast_tok.vocab_size
        ids = fast_tok.batch_encode(test_chunks)
        assert loaded.batch_encode(test_chunks) == ids
        assert np.array_equal(loaded.batch_decode(ids), fast_tok.batch_decode(ids))
    with pytest.raises(ValueError, match="not 'binning'"):
        BinningTokenizer.load(path)


def test_relaxed_decode_pads_truncates_and_counts(fast_tok, test_chunks):
    ids = fast_tok.encode(test_chunks[0])
    assert len(ids) >= 2
    tok = FastTokenizer.fit(test_chunks, vocab_size=256)  # fresh counters
    ids = tok.encode(test_chunks[0])
    short = tok.decode(ids[:-1])
    long = tok.decode(ids + ids)
    assert short.shape == long.shape == (T, D)
    assert tok.decode_calls == 2 and tok.decode_failures == 2
    assert np.allclose(long, tok.decode(ids))  # truncating the repeat gives the original
    tok.decode(ids)
    assert tok.decode_failures == 2 and tok.decode_failure_rate == pytest.approx(0.5)
    empty = tok.decode([])
    assert empty.shape == (T, D) and tok.decode_failures == 3


def test_strict_decode_raises_naming_counts(fast_tok, test_chunks):
    ids = fast_tok.encode(test_chunks[0])
    n_short = len(fast_tok.bpe.decode(ids[:-1]))
    with pytest.raises(TokenizerDecodeError, match=rf"decoded to {n_short} values.*T\*D = 35"):
        fast_tok.decode(ids[:-1], strict=True)


@pytest.mark.parametrize("bad", [-1, 10**6, 1.5, "7", True, None])
def test_invalid_ids_raise_clearly(fast_tok, bad):
    calls = fast_tok.decode_calls
    with pytest.raises(ValueError, match=r"id at position 2 is"):
        fast_tok.decode([3, 4, bad])
    assert fast_tok.decode_calls == calls  # rejected before counting as a decode


def test_out_of_range_error_names_valid_range(fast_tok):
    with pytest.raises(ValueError, match=rf"0\.\.{fast_tok.vocab_size - 1}"):
        fast_tok.decode([0, fast_tok.vocab_size])
    with pytest.raises(ValueError, match="flat sequence"):
        fast_tok.decode(np.zeros((2, 2), dtype=int))


@pytest.mark.parametrize("shape", [(4, 7), (5, 6), (35,), (1, 5, 7)])
def test_wrong_chunk_shape_raises_naming_expected(fast_tok, shape):
    with pytest.raises(ValueError, match=r"\(T, D\) = \(5, 7\)"):
        fast_tok.encode(np.zeros(shape))


def test_fit_rejects_vocab_smaller_than_alphabet(train_chunks):
    with pytest.raises(ValueError, match="47 base symbols"):
        FastTokenizer.fit(train_chunks, vocab_size=40, scale=10.0)


def test_alphabet_covers_every_reachable_coefficient(fast_tok):
    bound = math.ceil(math.sqrt(T) * fast_tok.scale)
    assert fast_tok.min_token == -bound
    vocab = fast_tok.bpe.get_vocab()
    assert all(chr(i) in vocab for i in range(2 * bound + 1))
    extreme = np.ones((T, D))  # the largest DC coefficient: round(sqrt(5) * 10) = 22
    assert fast_tok.chunk_to_coefficients(extreme)[:D].tolist() == [22] * D


def test_batch_paths_match_single_chunk_paths(fast_tok, test_chunks):
    chunks = test_chunks[:64]
    batch_ids = fast_tok.batch_encode(chunks)
    assert batch_ids == [fast_tok.encode(c) for c in chunks]
    batch_ids[3] = batch_ids[3][:-1]  # one broken row: only it is padded and counted
    before = fast_tok.decode_failures
    decoded = fast_tok.batch_decode(batch_ids)
    assert fast_tok.decode_failures == before + 1
    assert np.array_equal(decoded, np.stack([fast_tok.decode(ids) for ids in batch_ids]))
    with pytest.raises(ValueError, match=r"\(B, T, D\)"):
        fast_tok.batch_encode(chunks[:, :4])
