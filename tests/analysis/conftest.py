"""Tiny checkpoints for the analysis tests: untrained 1-layer models saved with the
trainer's own checkpoint code (tests/support/policy_toys.py), so every analysis runs end to
end through load_policy in a few seconds. Their success numbers mean nothing; the tests
check structure and internal consistency."""

import pytest


@pytest.fixture(autouse=True)
def _one_thread(one_thread):  # every analysis test (tests/conftest.py)
    yield


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory) -> dict[str, str]:
    from support.policy_toys import write_checkpoint

    root = tmp_path_factory.mktemp("analysis_ckpts")
    return {
        variant: str(write_checkpoint(root / variant, seed=i, variant=variant, max_context=24))
        for i, variant in enumerate(("mv", "icwm"))
    }
