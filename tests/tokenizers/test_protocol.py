"""One ActionTokenizer contract: FAST, binning and the models' stand-in all decode relaxed
by default (padded, counted in decode_failures) and raise with strict=True."""

import numpy as np
import pytest

from icwm.models.uniform import UniformTokenizer
from icwm.tokenizers import ActionTokenizer, BinningTokenizer, TokenizerDecodeError


def tokenizers(fast_tok):
    return {
        "fast": fast_tok,
        "binning": BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=32),
        "uniform": UniformTokenizer(chunk=5),
    }


@pytest.mark.parametrize("name", ["fast", "binning", "uniform"])
def test_every_tokenizer_meets_the_protocol(fast_tok, name):
    tok = tokenizers(fast_tok)[name]
    assert isinstance(tok, ActionTokenizer)
    chunk = np.linspace(-0.9, 0.9, 35).reshape(5, 7)
    ids = list(tok.encode(chunk))
    assert ids and all(0 <= i < tok.vocab_size for i in ids)
    before = tok.decode_failures
    assert tok.decode(ids).shape == (5, 7) and tok.decode_failures == before  # right length
    short = ids[:1]  # too few values for 5 x 7 (FAST: one id holds several characters)
    with pytest.raises(TokenizerDecodeError):
        tok.decode(short, strict=True)
    relaxed = tok.decode(short)  # the default is relaxed: padded, and counted
    assert relaxed.shape == (5, 7) and tok.decode_failures == before + 1
