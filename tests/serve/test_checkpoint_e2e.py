"""End to end with a real (tiny, briefly trained) checkpoint: ``icwm.train`` writes it,
``icwm.policy.loading.load_policy`` loads it, the server serves it on loopback, the
simulated tabletop robot probes through the client and then runs an episode."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from icwm.client import PolicyClient
from icwm.client.sim_robot import SimRobot
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread

AZIMUTHS = (30.0, 60.0)
K = 9  # the tabletop's keypoints: end-effector + 8 objects


def make_dataset(root: Path, episodes: int = 3, length: int = 14) -> Path:
    from icwm.data.store import Episode, EpisodeStore
    from icwm.envs.psi import camera_rig

    store = EpisodeStore(root, create=True)
    for e in range(episodes):
        rng = np.random.default_rng(e)
        ep = Episode(
            episode_id=f"reach-s{e:05d}", states=rng.normal(size=(length, 4)),
            actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
            proprio=rng.normal(size=(length, 8)).astype(np.float32), task="reach",
            instruction="reach the red block", success=True, seed=e,
        )  # fmt: skip
        store.write_episode(ep)
        for psi in camera_rig(AZIMUTHS):
            kp = rng.uniform(-1, 1, (length, K, 2)).astype(np.float32)
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, keypoints=kp)
    return root


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    from icwm.data.dataset import DatasetConfig
    from icwm.models.config import ModelConfig
    from icwm.tokenizers import BinningTokenizer
    from icwm.train.commands import run_training
    from icwm.train.config import TrainConfig

    tmp = tmp_path_factory.mktemp("ckpt")
    chunks = np.random.default_rng(0).uniform(-1, 1, (64, 5, 7))
    BinningTokenizer.fit(chunks, n_bins=16).save(tmp / "tok")
    model = ModelConfig(
        variant="icwm",
        obs_mode="keypoints",
        n_keypoints=K,
        n_context=2,
        clip_steps=5,
        d_model=32,
        n_layer=1,
        n_head=2,
        keypoint_hidden=32,
        max_context=24,
    )  # the default 16 cannot hold a 20-clip probe pool
    cfg = TrainConfig(
        model=model, tokenizer=str(tmp / "tok"), out=str(tmp / "run"), steps=4, batch_size=4,
        data=DatasetConfig(path=str(make_dataset(tmp / "ds")), views="stored",
                           obs_mode="keypoints"),
        lr=1e-3, warmup_steps=1, log_every=2, ckpt_every=4,
    )  # fmt: skip
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run_training(dataclasses.replace(cfg))
    finally:
        torch.set_num_threads(threads)


def test_trained_checkpoint_serves_a_probed_sim_robot(trained_run):
    from icwm.envs import make_env
    from icwm.policy.loading import load_policy

    policy = load_policy(trained_run)
    server = PolicyServer(policy, ServerOptions(port=0, ping_interval_s=None))
    assert server.meta.obs_shape == (K, 2) and server.meta.clip_steps == 5
    env = make_env("tabletop", task="reach_red_block", obs_mode="keypoints")
    robot = SimRobot(env, seed=0)
    try:
        with ServerThread(server) as url:
            client = PolicyClient(url)
            assert client.metadata["variant"] == "icwm" and client.metadata["chunk_size"] == 5
            assert client.probe(robot, n_probes=20, seed=0)["pool_size"] == 20
            (session,) = server.sessions.values()
            served = session.policy
            assert served is not policy and served.pool.actions.shape == (20, 5, 7)
            assert policy.pool is None  # the loaded policy itself holds no session's pool
            # A reference copy with the same pool and the same RNG state must give exactly
            # the served chunks: the wire path adds nothing and loses nothing.
            reference = policy.fork()
            reference.set_context(session.pool())
            steps = 0
            while steps < 20:
                obs = robot.get_observation()
                reference.rng = copy.deepcopy(served.rng)
                want = reference.predict_action({"keypoints": obs["keypoints"]}, robot.instruction)
                chunk = client.infer(obs, robot.instruction)
                np.testing.assert_array_equal(chunk, want)
                assert chunk.shape == (5, 7) and np.isfinite(chunk).all()
                for action in chunk:
                    robot.move_ee_delta(action)
                    steps += 1
            assert env.steps == 20
            client.close()
    finally:
        env.close()
