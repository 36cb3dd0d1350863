"""The Qwen ray-map token (icwm.models.qwen.raymap): shapes, the zero start, splicing."""

import numpy as np
import pytest
import torch

from icwm.envs.psi import CameraConfig
from icwm.envs.raymap import ray_map
from icwm.models.qwen.raymap import RayMapToken, splice_ray_tokens


def _maps(size=40):
    cams = [CameraConfig(azimuth_deg=a) for a in (30.0, 135.0)] + [CameraConfig(distance=0.9)]
    return torch.from_numpy(np.stack([ray_map(c, size) for c in cams]))


def test_one_token_per_map_zero_at_start_then_camera_dependent():
    torch.manual_seed(0)
    net = RayMapToken(hidden_size=24)
    maps = _maps()
    out = net(maps)
    assert out.shape == (3, 24)
    assert torch.count_nonzero(out) == 0  # the placeholder's own embedding at first
    out.pow(2).sum().backward()  # zero last layer: a gradient reaches it all the same
    torch.nn.init.normal_(net.out.weight, std=0.1)
    out = net(maps)
    assert not torch.allclose(out[0], out[1]) and not torch.allclose(out[0], out[2])
    assert net(_maps(17)).shape == (3, 24)  # any map size
    with pytest.raises(ValueError, match="ray maps must be"):
        net(maps[:, :3])


def test_splice_adds_tokens_at_the_placeholders_in_order():
    embeds = torch.randn(2, 5, 4, requires_grad=True)
    ids = torch.tensor([[1, 9, 2, 3, 9], [9, 1, 1, 1, 1]])
    rays = torch.arange(12.0).view(3, 4).requires_grad_(True)
    out = splice_ray_tokens(embeds, ids, 9, rays)
    torch.testing.assert_close(out[0, 1], embeds[0, 1] + rays[0])
    torch.testing.assert_close(out[0, 4], embeds[0, 4] + rays[1])
    torch.testing.assert_close(out[1, 0], embeds[1, 0] + rays[2])
    keep = ids != 9
    torch.testing.assert_close(out[keep], embeds[keep])
    out.sum().backward()
    assert rays.grad is not None and embeds.grad is not None
    with pytest.raises(ValueError, match="3 ray placeholder tokens"):
        splice_ray_tokens(embeds, ids, 9, rays[:2])


# --- hooked into QwenActionModel (the tiny random Qwen2.5-VL checkpoint) ------------------

CHUNK, IMAGE = 5, 56


@pytest.fixture(scope="module")
def exp_ray_model(tmp_path_factory):
    pytest.importorskip("transformers", minversion="5.0")
    from icwm.models.config import ModelConfig
    from icwm.models.qwen import QwenConfig, build_qwen_model
    from icwm.models.qwen.tiny import write_tiny_checkpoint
    from icwm.tokenizers.binning import BinningTokenizer

    path = write_tiny_checkpoint(tmp_path_factory.mktemp("qwen") / "tiny")
    tok = BinningTokenizer(time_horizon=CHUNK, action_dim=7, normalizer=None, n_bins=32)
    cfg = ModelConfig(variant="exp_ray", backbone="qwen", obs_mode="rgb", chunk=CHUNK,
                      max_action_tokens=8)  # fmt: skip
    torch.manual_seed(0)
    qcfg = QwenConfig(path=str(path), dtype="float32", image_size=IMAGE)
    return build_qwen_model(cfg, tok, qcfg)


def _batch(b=2, seed=0):
    rng = np.random.default_rng(seed)
    cams = [CameraConfig(azimuth_deg=a) for a in (30.0, 150.0)][:b]
    return {
        "query_obs": torch.as_tensor(rng.integers(0, 256, (b, 3, 64, 64), dtype=np.uint8)),
        "instruction": ["reach the red block"] * b,
        "camera": torch.tensor([[c.azimuth_deg, c.elevation_deg] for c in cams]),
        "actions": torch.as_tensor(rng.uniform(-1, 1, (b, CHUNK, 7)), dtype=torch.float32),
        "ray_map": torch.from_numpy(np.stack([ray_map(c, 64) for c in cams])),
    }


def test_exp_ray_prompt_has_one_ray_token_after_the_query_image_and_no_camera_words(
    exp_ray_model,
):
    from icwm.models.qwen.sequence import batch_rows

    m = exp_ray_model
    enc = m.builder.encode(batch_rows(_batch())[0], with_target=False)
    ids = enc.ids
    assert ids.count(m.ray_token_id) == 1 and len(enc.images) == 1
    last_image = max(i for i, t in enumerate(ids) if t == m.backbone.config.image_token_id)
    assert ids.index(m.ray_token_id) > last_image
    assert "azimuth" not in m.tokenizer.decode(ids)


def test_exp_ray_trains_its_ray_token_and_the_camera_changes_the_action(exp_ray_model):
    m = exp_ray_model
    batch = _batch(seed=1)
    with pytest.raises(ValueError, match="needs batch\\['ray_map'\\]"):
        m.loss({k: v for k, v in batch.items() if k != "ray_map"})
    m.ray.out.weight.grad = None
    loss = m.loss(batch)
    loss.backward()
    assert m.ray.out.weight.grad is not None and m.ray.out.weight.grad.abs().sum() > 0
    opt = torch.optim.SGD([p for p in m.parameters() if p.requires_grad], lr=0.1)
    opt.step()
    opt.zero_grad()
    assert m.loss(batch).item() < loss.item()
    # Two cameras, one image: once the ray net is non-zero the first-step logits differ,
    # and the cached (prefix) path agrees with the uncached one for each.
    with torch.no_grad():
        torch.nn.init.normal_(m.ray.out.weight, std=0.5)
    m.eval()
    one_image = {**batch, "query_obs": batch["query_obs"][:1].expand(2, -1, -1, -1)}
    from icwm.models.qwen.sequence import batch_rows

    logits = []
    for r in batch_rows(one_image):
        enc = m.builder.encode(r, False)
        logits.append(m._prefill(enc.ids, enc.images, 0, None, r["ray_map"][None])[0])
    assert not torch.allclose(logits[0], logits[1], atol=1e-4)
    context = m.encode_context(one_image)
    assert m.generate(one_image, context_cache=context) == m.generate(one_image)
    m.train()
