"""A small hand-made dataset whose frames encode where they came from."""

from __future__ import annotations

import numpy as np
import pytest

from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import SystemConfig, camera_rig

AZIMUTHS = (30.0, 60.0, 210.0, 240.0)
LENGTHS = (12, 9, 15)


def tagged_frames(view: int, episode: int, length: int, size: int = 8) -> np.ndarray:
    """uint8 [L, size, size, 3]: pixel (0,0) holds (view, episode, t)."""
    img = np.full((length, size, size, 3), 7, dtype=np.uint8)
    img[:, 0, 0, 0] = view
    img[:, 0, 0, 1] = episode
    img[:, 0, 0, 2] = np.arange(length)
    return img


def make_store(root, azimuths=AZIMUTHS, lengths=LENGTHS) -> tuple[EpisodeStore, list[SystemConfig]]:
    store = EpisodeStore(root, create=True)
    rig = camera_rig(azimuths)
    for e, L in enumerate(lengths):
        rng = np.random.default_rng(e)
        actions = rng.uniform(-1, 1, (L, 7)).astype(np.float32)
        actions[:, 6] = 100 * e + np.arange(L)  # tag: gripper slot holds (episode, t)
        ep = Episode(
            episode_id=f"reach-s{e:05d}",
            states=rng.normal(size=(L, 4)),
            actions=actions,
            proprio=rng.normal(size=(L, 8)).astype(np.float32),
            task="reach",
            instruction=f"reach target {e}",
            success=True,
            seed=e,
        )
        store.write_episode(ep)
        for v, psi in enumerate(rig):
            kp = np.zeros((L, 3, 2), np.float32)
            kp[:, 0, 0] = v
            store.write_view(ep.episode_id, psi.to_dict(), psi.key, tagged_frames(v, e, L), kp)
    return store, rig


@pytest.fixture
def small_store(tmp_path):
    return make_store(tmp_path / "ds")


@pytest.fixture
def store_factory():
    """make_store itself, for tests that need other lengths or azimuths."""
    return make_store
