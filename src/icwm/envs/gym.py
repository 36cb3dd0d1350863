"""Gymnasium environments around the native envs (optional: ``pip install -e '.[gym]'``).

``import icwm`` registers, once gymnasium is imported (see ``icwm._gym_hook``)::

    gymnasium.make("icwm/Tabletop-v0", task="reach_red_block", psi=45.0, obs_mode="rgb")
    gymnasium.make("icwm:icwm/Tabletop-v0", ...)       # imports icwm itself
    gymnasium.make("icwm/Libero-v0", task="libero_object:0")   # needs the [libero] extra

``psi`` is a ``SystemConfig``, its dict (``SystemConfig.to_dict()``) or a number (the
camera azimuth in degrees, everything else the env's default). Other keyword arguments go
to the native config (``TabletopConfig`` / ``LiberoConfig``: ``image_size``,
``wrist_camera``, ``max_steps``, ...). The native env stays what icwm uses inside (data
collection, evaluation); it is ``env.unwrapped.native``, an ``icwm.envs.interface.Env``
(the wrappers themselves follow gymnasium's interface, not that one).

Observations are the native dict, as a ``spaces.Dict``: ``image`` / ``wrist_image``
uint8 [S, S, 3], ``keypoints`` float32 [K, 2], ``proprio`` float32 [8]. Actions: float32
[7] in [-1, 1] (see ``icwm.envs.tabletop``). ``reset(seed=s)`` draws a layout from ``s``;
``reset(options={"init_state": k})`` starts from the task's k-th fixed initial state (the
evaluation's episodes). Reward 1.0 on success, which terminates; the task's step limit
truncates. ``info["is_success"]`` on every step (the key gymnasium's tools read).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from icwm.envs.interface import Env
from icwm.envs.psi import SystemConfig

ENV_IDS: dict[str, str] = {
    "icwm/Tabletop-v0": "icwm.envs.gym:TabletopGymEnv",
    "icwm/Libero-v0": "icwm.envs.gym:LiberoGymEnv",
}


def register_envs() -> None:
    """Register the ``icwm/*`` ids with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, disable_env_checker=False)


def as_psi(psi: SystemConfig | dict | float | int | None, default: SystemConfig) -> SystemConfig:
    """``psi`` argument -> SystemConfig (a number is the camera azimuth in degrees)."""
    if psi is None:
        return default
    if isinstance(psi, SystemConfig):
        return psi
    if isinstance(psi, dict):
        return SystemConfig.from_dict(psi)
    if isinstance(psi, (int, float)) and not isinstance(psi, bool):
        return default.with_azimuth(float(psi))
    raise TypeError(
        f"psi must be a SystemConfig, its dict or an azimuth in degrees, got {type(psi).__name__}"
    )


class _IcwmGymEnv(gymnasium.Env):
    """What both wrappers share; subclasses build ``self.native`` and say K and modes."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, native: Env, render_mode: str | None, n_keypoints: int) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: None, "
                + ", ".join(self.metadata["render_modes"])
            )
        self.native = native
        self.render_mode = render_mode
        cfg = native.cfg
        size = cfg.image_size
        image = spaces.Box(0, 255, (size, size, 3), np.uint8)
        obs: dict[str, spaces.Space] = {}
        if cfg.obs_mode == "rgb":
            obs["image"] = image
        elif cfg.obs_mode == "keypoints":
            # Normalised image coordinates; a point outside the image lies outside [-1, 1].
            obs["keypoints"] = spaces.Box(-np.inf, np.inf, (n_keypoints, 2), np.float32)
        if cfg.wrist_camera and self._has_wrist(cfg):
            obs["wrist_image"] = image
        # Positions (m), angles (rad), finger openings: all well inside +-10.
        obs["proprio"] = spaces.Box(-10.0, 10.0, (8,), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self._last_image: np.ndarray | None = None

    @staticmethod
    def _has_wrist(cfg: Any) -> bool:
        return True

    @property
    def psi(self) -> SystemConfig:
        return self.native.psi

    @property
    def instruction(self) -> str:
        return self.native.instruction

    def _wrap_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {k: np.asarray(obs[k], dtype=s.dtype) for k, s in self.observation_space.items()}
        self._last_image = out.get("image")
        return out

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        init_state = options.pop("init_state", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; valid: init_state")
        # Unseeded resets draw the layout seed from the env's generator, so a sequence of
        # resets after reset(seed=s) is reproducible.
        layout_seed = seed if seed is not None else int(self.np_random.integers(2**31 - 1))
        obs, info = self.native.reset(seed=layout_seed, init_state=init_state)
        info = {**info, "is_success": bool(info.get("success", False))}
        return self._wrap_obs(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.native.step(np.asarray(action))
        info = {**info, "is_success": bool(info.get("success", False))}
        return self._wrap_obs(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """[S, S, 3] uint8 of the psi camera (``render_mode="rgb_array"``), else None."""
        if self.render_mode is None:
            return None
        if self._last_image is not None:
            return self._last_image.copy()
        return np.asarray(self.native.render_views([self.native.psi.camera], "rgb")[0])

    def close(self) -> None:
        native = self.__dict__.pop("native", None)
        if native is not None:
            native.close()


class TabletopGymEnv(_IcwmGymEnv):
    """``icwm/Tabletop-v0``: the MuJoCo tabletop (``icwm.envs.tabletop.TabletopEnv``)."""

    def __init__(
        self,
        task: str = "reach_red_block",
        psi: SystemConfig | dict | float | None = None,
        obs_mode: str = "rgb",
        render_mode: str | None = None,
        image_size: int = 96,
        **kwargs: Any,
    ) -> None:
        from icwm.envs import make_env
        from icwm.envs.tabletop import N_KEYPOINTS

        native = make_env(
            "tabletop",
            task=task,
            psi=as_psi(psi, SystemConfig()),
            obs_mode=obs_mode,
            image_size=image_size,
            **kwargs,
        )
        super().__init__(native, render_mode, N_KEYPOINTS)
        self.metadata = {**self.metadata, "render_fps": native.cfg.control_hz}


class LiberoGymEnv(_IcwmGymEnv):
    """``icwm/Libero-v0``: a LIBERO task (``icwm.envs.libero.env.LiberoEnv``)."""

    def __init__(
        self,
        task: str = "libero_object:0",
        psi: SystemConfig | dict | float | None = None,
        obs_mode: str = "rgb",
        render_mode: str | None = None,
        **kwargs: Any,
    ) -> None:
        from icwm.envs import make_env
        from icwm.envs.libero.env import DEFAULT_PSI

        native = make_env(
            "libero", task=task, psi=as_psi(psi, DEFAULT_PSI), obs_mode=obs_mode, **kwargs
        )
        super().__init__(native, render_mode, 1 + len(native.object_names))

    @staticmethod
    def _has_wrist(cfg: Any) -> bool:
        return cfg.obs_mode == "rgb"  # LiberoEnv renders the wrist camera in rgb mode only
