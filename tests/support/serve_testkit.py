"""Test kit for tests/serve: a served ContextEchoPolicy on loopback and a numpy point robot.
(shared through the tests/support package.)"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from icwm.models.config import SmallBackboneConfig
from icwm.serve.echo_policy import ContextEchoPolicy
from icwm.serve.server import PolicyServer, ServerOptions

OBS_SHAPE = (16, 16, 3)
AZIMUTHS = (30.0, 60.0)
K = 9  # the tabletop's keypoints: end-effector + 8 objects


class PointRobot:
    """A robot whose end-effector is a point moving in a box; its image's brightness
    encodes the end-effector x (so clips carry information the echo policy can read)."""

    def __init__(self, lo=(-0.3, -0.3, 0.0), hi=(0.3, 0.3, 0.4)):
        self.lo, self.hi = np.array(lo), np.array(hi)
        self.home_pose = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])
        self.pose = self.home_pose.copy()
        self.moves: list[np.ndarray] = []

    action_scale = (0.05, 0.5)

    def get_observation(self):
        level = np.uint8(round(255 * (self.pose[0] - self.lo[0]) / (self.hi[0] - self.lo[0])))
        return {"image": np.full(OBS_SHAPE, level, np.uint8)}

    def move_ee_delta(self, action):
        action = np.asarray(action)
        assert action.shape == (7,) and np.abs(action).max() <= 1.0
        self.moves.append(action)
        self.pose[:3] += action[:3] * self.action_scale[0]
        self.pose[3:] += action[3:6] * self.action_scale[1]

    def home(self):
        self.pose = self.home_pose.copy()

    def ee_pose(self):
        return self.pose.copy()

    def workspace_box(self):
        return self.lo, self.hi


def make_server(**options) -> PolicyServer:
    """A PolicyServer around a ContextEchoPolicy on 127.0.0.1, any free port."""
    policy = ContextEchoPolicy(obs_shape=OBS_SHAPE, chunk_size=5, clip_steps=3)
    opts = ServerOptions(host="127.0.0.1", port=0, ping_interval_s=None, **options)
    return PolicyServer(policy, opts)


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


def train_tiny_checkpoint(tmp: Path) -> Path:
    """A tiny icwm keypoints checkpoint trained for 4 steps on random data (a few seconds)."""
    import torch

    from icwm.data.dataset import DatasetConfig
    from icwm.models.config import ModelConfig
    from icwm.tokenizers import BinningTokenizer
    from icwm.train.commands import run_training
    from icwm.train.config import TrainConfig

    chunks = np.random.default_rng(0).uniform(-1, 1, (64, 5, 7))
    BinningTokenizer.fit(chunks, n_bins=16).save(tmp / "tok")
    model = ModelConfig(
        variant="icwm",
        obs_mode="keypoints",
        n_keypoints=K,
        n_context=2,
        clip_steps=5,  # the default 16 cannot hold a 20-clip probe pool
        max_context=24,
        small=SmallBackboneConfig(d_model=32, n_layer=1, n_head=2, keypoint_hidden=32),
    )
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
