"""icwm analyze identifiability end to end on a tiny checkpoint, and Psi(T) extraction."""

import numpy as np
import pytest
import torch

from icwm import cli
from icwm.analysis.psi_states import context_states


def test_identifiability_end_to_end_through_cli(tiny_runs, tmp_path):
    out = tmp_path / "an"
    cli.main(["analyze", "identifiability", "--checkpoint", tiny_runs["icwm"],
              "--out-dir", str(out), "--fit-azimuths", "30,90,240",
              "--test-azimuths", "45,135,225", "--pools-per-view", "1",
              "--samples-per-pool", "8", "--n-probes", "6"])  # fmt: skip
    md = (out / "analysis_identifiability.md").read_text()
    assert "## Analysis: identifiability" in md and "Numbers from small" in md
    assert (out / "identifiability_tsne.png").stat().st_size > 1000
    saved = np.load(out / "identifiability_states.npz")
    assert saved["x"].shape == (6 * 8, 32)  # 6 views x 8 contexts, d_model 32
    assert sorted(set(saved["azimuth"])) == [30, 45, 90, 135, 225, 240]
    lines = (out / "identifiability_probe.csv").read_text().splitlines()
    assert lines[0] == "azimuth,probe_error_deg,silhouette"
    rows = [line.split(",") for line in lines[1:]]
    assert [r[0] for r in rows] == ["45", "135", "225", "all held-out"]
    errors = [float(r[1]) for r in rows]
    assert all(0 <= e <= 180 for e in errors)
    # The pooled error is the mean of the per-view errors (equal samples per view).
    assert errors[-1] == pytest.approx(np.mean(errors[:3]), abs=0.1)
    assert all(-1 <= float(r[2]) <= 1 for r in rows)
    # A rerun reuses the saved states (resume) and gives the same table.
    cli.main(["analyze", "identifiability", "--checkpoint", tiny_runs["icwm"],
              "--out-dir", str(out), "--fit-azimuths", "30,90,240",
              "--test-azimuths", "45,135,225", "--pools-per-view", "1",
              "--samples-per-pool", "8", "--n-probes", "6"])  # fmt: skip
    assert (out / "identifiability_probe.csv").read_text().splitlines() == lines


def test_context_states_pooling_and_layers(tiny_runs):
    from icwm.policy.loading import load_policy

    model = load_policy(tiny_runs["icwm"]).model
    rng = np.random.default_rng(0)
    batch = {
        "context_start": torch.from_numpy(rng.uniform(-1, 1, (3, 4, 9, 2)).astype(np.float32)),
        "context_actions": torch.from_numpy(rng.uniform(-1, 1, (3, 4, 5, 7)).astype(np.float32)),
        "context_end": torch.from_numpy(rng.uniform(-1, 1, (3, 4, 9, 2)).astype(np.float32)),
        "context_mask": torch.ones(3, 4, dtype=torch.bool),
        "query_obs": torch.from_numpy(rng.uniform(-1, 1, (3, 9, 2)).astype(np.float32)),
        "instruction": ["reach the red block"] * 3,
    }
    with torch.no_grad():
        clip_tokens = model.encode_context(batch).clip_tokens  # [B, N, 1, d]
    # Layer 0 = the clip tokens entering the decoder: mean / last are exact pools of them.
    np.testing.assert_allclose(context_states(model, batch, 0, "mean"),
                               clip_tokens.mean((1, 2)).numpy(), atol=1e-5)  # fmt: skip
    np.testing.assert_allclose(context_states(model, batch, 0, "last"),
                               clip_tokens[:, -1, -1].numpy(), atol=1e-5)  # fmt: skip
    # A masked-out clip does not count in the mean.
    masked = dict(batch, context_mask=torch.tensor([[1, 1, 1, 0]] * 3, dtype=torch.bool))
    np.testing.assert_allclose(context_states(model, masked, 0, "mean"),
                               clip_tokens[:, :3].mean((1, 2)).numpy(), atol=1e-5)  # fmt: skip
    last = context_states(model, batch, -1, "mean")
    assert last.shape == (3, 32) and not np.allclose(last, context_states(model, batch, 0))
    act = context_states(model, batch, -1, "act")
    changed = dict(batch, context_end=batch["context_end"] + 0.5)
    assert not np.allclose(act, context_states(model, changed, -1, "act"))  # reads context
    with pytest.raises(ValueError, match="layer must be in"):
        context_states(model, batch, 5)
