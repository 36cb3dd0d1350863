"""A tiny Qwen2.5-VL checkpoint (written by the training loop) through ``icwm eval`` and
``icwm serve``: probing a pool of 20 on the 64 px tabletop, N=5 clips per step, the
ablations by omission (the default for Qwen) and by zeroing, relaxed decoding counted."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("transformers", minversion="5.0")

from icwm.eval.config import EvalConfig  # noqa: E402
from icwm.eval.harness import run_evaluation  # noqa: E402
from icwm.eval.results import ResultStore  # noqa: E402
from icwm.policy.icwm_policy import ModelPolicy  # noqa: E402
from icwm.policy.loading import load_policy  # noqa: E402

SIZE, N, CLIP = 64, 5, 5


class RgbSamples:
    """Training samples in the SAMPLE_KEYS layout at the env's 64 px."""

    def __len__(self) -> int:
        return 4

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng(i)

        def images(*shape):
            return torch.from_numpy(rng.integers(0, 256, (*shape, 3, SIZE, SIZE), dtype=np.uint8))

        return {
            "query_obs": images(),
            "context_start": images(N),
            "context_end": images(N),
            "context_actions": torch.from_numpy(rng.uniform(-1, 1, (N, CLIP, 7))).float(),
            "context_mask": torch.ones(N, dtype=torch.bool),
            "instruction": "reach the red block",
            "camera": torch.tensor([30.0, 35.0]),
            "proprio": torch.zeros(8),
            "actions": torch.from_numpy(rng.uniform(-1, 1, (5, 7))).float(),
            "psi_key": "az030",
        }


@pytest.fixture(scope="module")
def qwen_run(tmp_path_factory) -> Path:
    from icwm.data.dataset import DatasetConfig, collate
    from icwm.models import build_model
    from icwm.models.config import ModelConfig
    from icwm.models.qwen import QwenConfig
    from icwm.models.qwen.tiny import write_tiny_checkpoint
    from icwm.tokenizers.binning import BinningTokenizer
    from icwm.train.config import TrainConfig
    from icwm.train.loop import fit

    tmp = tmp_path_factory.mktemp("qwen-run")
    tokenizer = BinningTokenizer(time_horizon=5, action_dim=7, normalizer=None, n_bins=16)
    tokenizer.save(tmp / "tok")
    model_cfg = ModelConfig(
        variant="icwm",
        backbone="qwen",
        obs_mode="rgb",
        image_size=SIZE,
        n_context=N,
        max_action_tokens=35,  # binning: 5 x 7 ids per chunk; the env's 64 px resized to 56
        qwen=QwenConfig(
            dtype="float32", image_size=56, path=str(write_tiny_checkpoint(tmp / "tiny-qwen"))
        ),
    )
    cfg = TrainConfig(
        model=model_cfg, data=DatasetConfig(path="unused", obs_mode="rgb"),
        tokenizer=str(tmp / "tok"), out=str(tmp / "run"), steps=1, batch_size=2, lr=1e-3,
        warmup_steps=0, log_every=1, ckpt_every=1,
    )  # fmt: skip
    torch.manual_seed(0)
    return fit(cfg, build_model(model_cfg, tokenizer), RgbSamples(), collate, tokenizer)


def test_load_policy_restores_the_qwen_settings(qwen_run):
    policy = load_policy(qwen_run, n_context=N)
    assert type(policy.model).__name__ == "QwenActionModel"
    assert policy.cfg.qwen.image_size == 56 and policy.cfg.qwen.dtype == "float32"
    assert policy.model.qcfg.image_size == 56
    meta = policy.metadata()
    assert meta["obs_shape"] == [SIZE, SIZE, 3] and meta["n_context"] == N
    # The paper's ablations leave the clips' images / actions out of the prompt.
    assert load_policy(qwen_run, ablation="no_images").ablation_mode == "omit"
    assert load_policy(qwen_run, ablation="no_images", ablation_mode="zero").ablation_mode == "zero"


def test_icwm_eval_runs_a_qwen_checkpoint_with_probing(qwen_run, tmp_path):
    for ablation in ("none",):
        cfg = EvalConfig(
            checkpoint=str(qwen_run), suite="reach_red_block", azimuths="30,45", episodes=1,
            max_steps=5, n_probes=20, ablation=ablation, workers=1,
            out=str(tmp_path / f"{ablation}.jsonl"),
        )  # fmt: skip
        records = ResultStore(run_evaluation(cfg, show_progress=False)).records()
        assert len(records) == 2 and {r.azimuth_deg for r in records} == {30.0, 45.0}
        for r in records:
            assert r.error is None, r.error
            assert r.steps == 5 and r.n_context == N and r.variant == "icwm"
            assert 0 <= r.decode_failures <= 1  # one chunk of 5 steps per episode


def _rgb_robot(azimuth: float):
    from icwm.client.sim_robot import SimRobot
    from icwm.envs.psi import SystemConfig
    from icwm.envs.tabletop import TabletopConfig, TabletopEnv

    psi = SystemConfig().with_azimuth(azimuth)
    env = TabletopEnv(
        TabletopConfig(task="reach_red_block", obs_mode="rgb", image_size=SIZE, psi=psi)
    )
    return env, SimRobot(env, seed=0)


def test_icwm_serve_runs_a_qwen_checkpoint(qwen_run):
    from icwm.client import PolicyClient
    from icwm.serve.server import PolicyServer, ServerOptions, ServerThread

    policy = load_policy(qwen_run)
    server = PolicyServer(policy, ServerOptions(port=0, ping_interval_s=None))
    assert server.meta.obs_shape == (SIZE, SIZE, 3)
    env, robot = _rgb_robot(45.0)
    try:
        with ServerThread(server) as url:
            client = PolicyClient(url)
            assert client.probe(robot, n_probes=20, seed=0)["pool_size"] == 20
            (session,) = server.sessions.values()
            served = session.policy
            reference = policy.fork()
            reference.set_context(session.pool())
            for _ in range(2):
                obs = robot.get_observation()
                reference.rng = copy.deepcopy(served.rng)
                want = reference.predict_action({"image": obs["image"]}, robot.instruction)
                chunk = client.infer(obs, robot.instruction)
                np.testing.assert_array_equal(chunk, want)
                assert chunk.shape == (5, 7) and np.isfinite(chunk).all()
                robot.move_ee_delta(chunk[0])
            client.close()
    finally:
        env.close()


@pytest.mark.slow  # ~12-18 s each here; tests/models/test_qwen.py checks it per model call
@pytest.mark.parametrize("sampling", ["per_step", "per_episode"])
@pytest.mark.parametrize("ablation", ["none", "no_actions", "no_images", "no_context"])
def test_cached_policy_acts_as_the_uncached_one(qwen_run, ablation, sampling):
    """Same chunks with the pool cache as without (the cache is keyed by the ablation),
    and the omission differs from zeroing (the prompts are not the same)."""
    base = load_policy(qwen_run)
    env, robot = _rgb_robot(120.0)
    try:
        pool = base.probe(env, n_probes=20, rng=np.random.default_rng(0))
        obs = robot.get_observation()
    finally:
        env.close()
    chunks = {}
    modes = ("auto", "zero") if ablation in ("no_actions", "no_images") else ("auto",)
    for mode in modes:
        for use_cache in (True, False):
            p = ModelPolicy(
                base.model, base.tokenizer, context_sampling=sampling, ablation=ablation,
                use_cache=use_cache, seed=3, ablation_mode=mode,
            )  # fmt: skip
            p.set_context(pool)
            chunks[mode, use_cache] = [p.predict_action(obs, "reach the red block") for _ in "ab"]
        np.testing.assert_array_equal(chunks[mode, True], chunks[mode, False])
    if len(modes) == 2:
        enc = {
            mode: base.model.builder.encode(_sample(pool, obs), False, abl)
            for mode, abl in (("auto", ablation), ("zero", "none"))
        }
        assert enc["auto"].ids != enc["zero"].ids


def _sample(pool, obs) -> dict:
    from icwm.policy.icwm_policy import to_model_obs

    return {
        "context_start": to_model_obs(pool.start_obs[:N], "rgb"),
        "context_end": to_model_obs(pool.end_obs[:N], "rgb"),
        "context_actions": torch.from_numpy(pool.actions[:N]),
        "query_obs": to_model_obs(obs["image"], "rgb"),
        "instruction": "reach the red block",
    }
