"""Every shipped policy is an icwm.policy.base.Policy, and the tokenizers one protocol."""

import numpy as np
import pytest

from icwm.policy.base import Policy
from icwm.policy.expert import ExpertPolicy
from icwm.policy.icwm_policy import ModelPolicy
from icwm.serve.echo_policy import ContextEchoPolicy
from icwm.tokenizers import ActionTokenizer, TokenizerDecodeError
from support.policy_toys import tiny_model, tokenizer


def test_every_policy_subclasses_the_base_class():
    policies = [ExpertPolicy(), ContextEchoPolicy(), ModelPolicy(tiny_model(), tokenizer())]
    for p in policies:
        assert isinstance(p, Policy), type(p).__name__
        assert isinstance(p.uses_context, bool) and p.decode_failures == 0
    assert [p.uses_context for p in policies] == [False, False, True]


def test_model_policy_decodes_relaxed_through_the_protocol():
    tok = tokenizer()
    assert isinstance(tok, ActionTokenizer)
    with pytest.raises(TokenizerDecodeError):
        tok.decode([1, 2, 3], strict=True)
    p = ModelPolicy(tiny_model(), tok)
    chunk = p._decode([1, 2, 3])  # 3 ids for a 5 x 7 chunk: padded and counted
    assert chunk.shape == (5, 7) and p.decode_failures == 1 and tok.decode_failures == 1
    assert np.all(np.abs(chunk) <= 1.0)
