"""What a server announces (``ServerMetadata``) and the checks of incoming data against it.

Every check raises ``ProtocolError`` with a message that names the field, what arrived and
what was expected, so a robot integrator can fix the client from the error alone.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from icwm.serve.protocol import ProtocolError, short_names

ACTION_DIM = 7  # LIBERO layout (dx, dy, dz, droll, dpitch, dyaw, gripper), see icwm.types
OBS_MODES: dict[str, tuple[str, str]] = {  # obs mode -> (observation key, dtype)
    "rgb": ("image", "uint8"),
    "keypoints": ("keypoints", "float32"),
}
MAX_INSTRUCTION_CHARS = 1000


@dataclasses.dataclass(frozen=True)
class ServerMetadata:
    """The contract of one served policy; sent to every client on connect."""

    obs_mode: str  # "rgb" | "keypoints"
    obs_shape: tuple[int, ...]  # [H, W, 3] or [K, 2]: one observation, no batch dim
    variant: str = "icwm"  # "mv" | "exp" | "icwm"
    context_size: int = 5  # N clips the policy samples from the pool per step
    chunk_size: int = 5  # T actions per reply
    action_dim: int = ACTION_DIM
    proprio_dim: int = 0  # length of obs["proprio"] if fixed; 0: any length
    use_proprio: bool = False  # the policy reads obs["proprio"] (the paper's default: no)
    clip_steps: int | None = None  # actions per probe clip the policy was trained on
    model: str = ""  # a human-readable name of the checkpoint / model
    max_pool_size: int = 256

    def __post_init__(self) -> None:
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {self.obs_mode!r} unknown; valid: {sorted(OBS_MODES)}")
        if not self.obs_shape or any(int(s) <= 0 for s in self.obs_shape):
            raise ValueError(f"obs_shape must be positive ints, got {self.obs_shape}")

    @property
    def obs_key(self) -> str:
        return OBS_MODES[self.obs_mode][0]

    @property
    def obs_dtype(self) -> str:
        return OBS_MODES[self.obs_mode][1]

    @property
    def image_size(self) -> tuple[int, int] | None:
        return tuple(self.obs_shape[:2]) if self.obs_mode == "rgb" else None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(
            obs_shape=list(self.obs_shape),
            obs_key=self.obs_key,
            obs_dtype=self.obs_dtype,
            image_size=list(self.image_size) if self.image_size else None,
            action_space={"shape": [self.action_dim], "low": -1.0, "high": 1.0},
        )
        return d

    @classmethod
    def from_policy(cls, meta: dict[str, Any], **overrides: Any) -> ServerMetadata:
        """From ``Policy.metadata()``. Accepts ``obs_shape`` directly, or ``image_size``
        (rgb) / ``num_keypoints`` (keypoints) to build it; unknown keys are ignored."""
        d = {**meta, **overrides}
        if not d.get("model") and d.get("backbone"):
            d["model"] = str(d["backbone"])
        mode = d.get("obs_mode")
        if mode not in OBS_MODES:
            raise ValueError(
                f"policy metadata needs obs_mode in {sorted(OBS_MODES)}, got {mode!r}: {meta}"
            )
        shape = d.get("obs_shape")
        if shape is None and mode == "rgb" and d.get("image_size") is not None:
            size = d["image_size"]
            h, w = (size, size) if isinstance(size, int) else tuple(size)[:2]
            shape = (h, w, 3)
        if shape is None and mode == "keypoints" and d.get("num_keypoints") is not None:
            shape = (int(d["num_keypoints"]), 2)
        if shape is None:
            raise ValueError(f"policy metadata gives no obs_shape/image_size/num_keypoints: {meta}")
        fields = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in fields}
        kwargs["obs_shape"] = tuple(int(s) for s in shape)
        return cls(**kwargs)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ServerMetadata:
        return cls.from_policy(d)


def check_array(
    value: Any, name: str, dtype: str, shape: tuple[int | None, ...], finite: bool = True
) -> np.ndarray:
    """``value`` must be an ndarray of ``dtype`` and ``shape`` (None: any size there)."""
    if not isinstance(value, np.ndarray):
        raise ProtocolError(
            f"{name} must be a numpy array of dtype {dtype} and shape {_fmt(shape)}, "
            f"got {type(value).__name__}"
        )
    if value.dtype.name != dtype:
        raise ProtocolError(f"{name} has dtype {value.dtype.name}, expected {dtype}")
    wrong = value.ndim != len(shape) or any(
        e is not None and s != e for s, e in zip(value.shape, shape, strict=True)
    )
    if wrong:
        raise ProtocolError(f"{name} has shape {tuple(value.shape)}, expected {_fmt(shape)}")
    if finite and value.dtype.kind == "f" and not np.isfinite(value).all():
        raise ProtocolError(f"{name} contains NaN or infinite values")
    return value


def _fmt(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"


def check_actions(value: Any, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
    arr = check_array(value, name, "float32", shape)
    if arr.size and np.abs(arr).max() > 1.0 + 1e-5:
        raise ProtocolError(
            f"{name} must lie in [-1, 1] (normalised actions), max |a| = {np.abs(arr).max():.3g}"
        )
    return arr


def check_obs_dict(obs: Any, meta: ServerMetadata) -> dict[str, np.ndarray]:
    """The ``obs`` of an infer request: the obs-mode key, plus ``proprio`` where used."""
    if not isinstance(obs, dict):
        raise ProtocolError(f"obs must be a map of arrays, got {type(obs).__name__}")
    required = [meta.obs_key] + (["proprio"] if meta.use_proprio or meta.proprio_dim else [])
    allowed = set(required) | {"proprio"}
    missing = [k for k in required if k not in obs]
    if missing:
        raise ProtocolError(f"obs is missing key(s) {missing}; required: {required}")
    unknown = [k for k in obs if k not in allowed]
    if unknown:
        raise ProtocolError(
            f"obs has unknown key(s) {short_names(unknown)}; allowed: {sorted(allowed)}"
        )
    out = {
        meta.obs_key: check_array(
            obs[meta.obs_key], f"obs[{meta.obs_key!r}]", meta.obs_dtype, meta.obs_shape
        )
    }
    if "proprio" in obs:
        p = (meta.proprio_dim,) if meta.proprio_dim else (None,)
        out["proprio"] = check_array(obs["proprio"], "obs['proprio']", "float32", p)
    return out


def check_instruction(value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ProtocolError("instruction must be a non-empty string")
    if len(value) > MAX_INSTRUCTION_CHARS:
        raise ProtocolError(f"instruction longer than {MAX_INSTRUCTION_CHARS} characters")
    return value


def check_fields(message: dict[str, Any], required: tuple[str, ...], optional: tuple[str, ...]):
    """Names missing and unexpected fields of a request (``type`` is always allowed)."""
    kind = message["type"]
    missing = [k for k in required if k not in message]
    if missing:
        raise ProtocolError(f"{kind} is missing field(s) {missing}; required: {list(required)}")
    allowed = {"type", *required, *optional}
    unknown = [k for k in message if k not in allowed]
    if unknown:
        raise ProtocolError(
            f"{kind} has unknown field(s) {short_names(unknown)}; allowed: {sorted(allowed)}"
        )


def check_flag(message: dict[str, Any], key: str) -> bool:
    """An optional boolean field (absent or null: False)."""
    value = message.get(key)
    if value is None:
        return False
    if not isinstance(value, bool):
        raise ProtocolError(f"{key} must be true or false, got {type(value).__name__}")
    return value


PSI_FIELDS: dict[str, tuple[str, ...]] = {
    "camera": ("azimuth_deg", "elevation_deg", "distance", "fovy_deg", "lookat"),
    "morphology": ("link_scale", "spacer_m"),
}


def _finite(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ProtocolError(f"psi is not a SystemConfig dict: {name} must be a number")
    if not np.isfinite(value):
        raise ProtocolError(f"psi is not a SystemConfig dict: {name} must be finite")
    return float(value)


def check_psi(psi: Any):
    """The client's psi (absent, {} or ``SystemConfig.to_dict()``) -> a SystemConfig or None.
    Only the known fields, finite numbers and a 3-number ``lookat``; missing parts take
    their defaults. Checked without recursion, so any nesting is a clean error."""
    if psi is None or (isinstance(psi, dict) and not psi):
        return None
    if not isinstance(psi, dict):
        raise ProtocolError("psi must be a map (or absent)")
    from icwm.envs.psi import CameraConfig, Morphology, SystemConfig  # dataclasses only

    unknown = [k for k in psi if k not in PSI_FIELDS]
    if unknown:
        raise ProtocolError(
            f"psi is not a SystemConfig dict: unknown key(s) {short_names(unknown)}; "
            f"valid: {sorted(PSI_FIELDS)}"
        )
    parts: dict[str, dict[str, Any]] = {}
    for part, fields in PSI_FIELDS.items():
        d = psi.get(part, {})
        if not isinstance(d, dict):
            raise ProtocolError(f"psi is not a SystemConfig dict: psi[{part!r}] must be a map")
        unknown = [k for k in d if k not in fields]
        if unknown:
            raise ProtocolError(
                f"psi is not a SystemConfig dict: psi[{part!r}] has unknown key(s) "
                f"{short_names(unknown)}; valid: {list(fields)}"
            )
        parts[part] = {k: v for k, v in d.items() if k != "lookat"}
        for k, v in parts[part].items():
            parts[part][k] = _finite(v, f"{part}.{k}")
        if "lookat" in d:
            look = d["lookat"]
            if not isinstance(look, list) or len(look) != 3:
                raise ProtocolError("psi is not a SystemConfig dict: lookat must be 3 numbers")
            parts[part]["lookat"] = tuple(_finite(x, "camera.lookat") for x in look)
    try:
        return SystemConfig(CameraConfig(**parts["camera"]), Morphology(**parts["morphology"]))
    except (ValueError, TypeError) as e:
        raise ProtocolError(f"psi is not a SystemConfig dict: {str(e)[:200]}") from None
