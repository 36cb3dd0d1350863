"""``icwm data import-lerobot``: a local LeRobot v3 dataset as single-view icwm data.

A LeRobot dataset (e.g. LIBERO in LeRobot format) holds frames, actions and states of one
or more fixed cameras, but no simulator states: its episodes cannot be replayed, so
``icwm data render`` / ``probe`` cannot add other views to them. One camera is imported
as one view, usable as single-view training data (the single-view MV reference:
``icwm train --data.single-view AZ``). Datasets written by ``export-lerobot`` carry each
camera's psi in ``meta/info.json``; for others ``azimuth_deg`` labels the camera.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from icwm.data import lerobot_format as fmt
from icwm.data.store import Episode, EpisodeStore
from icwm.envs.psi import SystemConfig

NO_REPLAY = (
    "LeRobot datasets hold no simulator states: the imported episodes cannot be replayed, "
    "so icwm data render / probe cannot add views to them; use them as single-view "
    "training data (e.g. the single-view MV reference, --data.single-view AZ)"
)


@dataclasses.dataclass(frozen=True)
class ImportLeRobotConfig:
    """Import one camera of a local LeRobot v3 dataset as single-view icwm training data."""

    repo_dir: str  # the LeRobot dataset directory (meta/info.json, data/, videos/)
    out: str  # icwm dataset directory (created if missing; known episodes are skipped)
    camera: str = ""  # image feature to import, e.g. observation.images.image; "": the first
    azimuth_deg: float | None = None  # psi label of the camera (default: the export's, or 0)


def _table(pq, paths: list[Path], columns: list[str] | None = None):
    import pyarrow as pa

    if not paths:
        raise FileNotFoundError("no parquet files found")
    return pa.concat_tables([pq.read_table(p, columns=columns) for p in sorted(paths)])


class LeRobotReader:
    """Episodes of a LeRobot v3 dataset on disk: ``episode(i)`` -> frames of a camera,
    actions, states, task."""

    def __init__(self, root: str | Path) -> None:
        self.pa, self.pq = fmt.import_deps()
        self.root = Path(root)
        self.info = fmt.read_info(self.root)
        self.features: dict[str, Any] = self.info["features"]
        self.fps = int(self.info["fps"])
        eps = _table(self.pq, list((self.root / "meta" / "episodes").glob("*/*.parquet")))
        self.episodes = sorted(eps.to_pylist(), key=lambda r: r["episode_index"])
        self.cameras = [k for k, f in self.features.items() if f["dtype"] in ("video", "image")]
        self._videos: dict[Path, np.ndarray] = {}
        self._data: dict[tuple, tuple] = {}

    def camera_key(self, camera: str = "") -> str:
        if not self.cameras:
            raise ValueError(f"{self.root}: the dataset has no image or video feature")
        if not camera:
            return self.cameras[0]
        if camera not in self.cameras:
            raise ValueError(f"unknown camera {camera!r}; valid: {', '.join(self.cameras)}")
        return camera

    def _rows(self, ep: dict[str, Any], columns: list[str]):
        chunk, file = ep.get("data/chunk_index", 0), ep.get("data/file_index", 0)
        path = self.root / self.info["data_path"].format(chunk_index=chunk, file_index=file)
        key = (path, tuple(columns))
        if key not in self._data:  # keep one file's columns, grouped by episode
            table = self.pq.read_table(path, columns=[*columns, "episode_index", "frame_index"])
            cols = table.to_pydict()
            groups: dict[int, list[int]] = {}
            for i, e in enumerate(cols["episode_index"]):
                groups.setdefault(e, []).append(i)
            for sel in groups.values():
                sel.sort(key=lambda i: cols["frame_index"][i])
            self._data = {key: (cols, groups)}
        cols, groups = self._data[key]
        sel = groups.get(ep["episode_index"], [])
        return {c: [cols[c][i] for i in sel] for c in columns}

    def _video(self, path: Path) -> np.ndarray:
        if path not in self._videos:
            self._videos = {path: fmt.decode_video(path)}  # keep one file decoded
        return self._videos[path]

    def frames(self, ep: dict[str, Any], camera: str) -> np.ndarray:
        """uint8 [L, H, W, 3] of ``camera`` for episode row ``ep``."""
        L = ep["length"]
        if self.features[camera]["dtype"] == "image":
            cells = self._rows(ep, [camera])[camera]
            return np.stack([fmt.png_decode(c["bytes"]) for c in cells])
        pre = f"videos/{camera}/"
        path = self.root / self.info["video_path"].format(
            video_key=camera, chunk_index=ep[pre + "chunk_index"], file_index=ep[pre + "file_index"]
        )
        first = int(round(ep[pre + "from_timestamp"] * self.fps))
        out = self._video(path)[first : first + L]
        if len(out) != L:
            raise ValueError(
                f"{path}: episode {ep['episode_index']} needs {L} frames from "
                f"{first}, the file has {len(self._video(path))}"
            )
        return out

    def arrays(self, ep: dict[str, Any], keys: list[str]) -> dict[str, np.ndarray]:
        rows = self._rows(ep, keys)
        return {k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}


def import_lerobot(cfg: ImportLeRobotConfig) -> int:
    """Import one camera of ``cfg.repo_dir`` into ``cfg.out``; returns episodes written."""
    reader = LeRobotReader(cfg.repo_dir)
    camera = reader.camera_key(cfg.camera)
    if "action" not in reader.features or reader.features["action"]["shape"] != [7]:
        shape = reader.features.get("action", {}).get("shape")
        raise ValueError(
            f"icwm needs 7-D actions (dx, dy, dz, droll, dpitch, dyaw, gripper); "
            f"{cfg.repo_dir} has action shape {shape}"
        )
    views = reader.info.get("icwm", {}).get("views", {})
    view = next((v for v in views.values() if v.get("feature") == camera), None)
    psi = SystemConfig.from_dict(view["psi"]) if view else SystemConfig().with_azimuth(0.0)
    if cfg.azimuth_deg is not None:
        psi = psi.with_azimuth(cfg.azimuth_deg)
    state_key = "observation.state"
    has_state = reader.features.get(state_key, {}).get("shape") == [8]
    if not has_state:
        warnings.warn(
            f"{cfg.repo_dir}: no 8-D observation.state; proprio is stored as zeros", stacklevel=2
        )
    kp_key = camera.replace("observation.images.", "observation.keypoints.")
    has_kp = kp_key in reader.features
    warnings.warn(NO_REPLAY, stacklevel=2)
    print(f"import-lerobot: {NO_REPLAY}")
    tasks = {}
    tasks_path = reader.root / "meta" / "tasks.parquet"
    if tasks_path.is_file():
        t = reader.pq.read_table(tasks_path).to_pydict()
        tasks = dict(zip(t["task_index"], t["task"], strict=True))
    store = EpisodeStore(cfg.out, create=True)
    done = set(store.episode_ids())
    written = 0
    for ep in tqdm(reader.episodes, desc="import-lerobot", unit="ep"):
        eid = ep.get("icwm/episode_id") or f"lerobot-{ep['episode_index']:06d}"
        if eid in done:
            continue
        L = ep["length"]
        keys = ["action", "task_index"] + ([state_key] if has_state else [])
        arr = reader.arrays(ep, keys + ([kp_key] if has_kp else []))
        instruction = (ep.get("tasks") or [tasks.get(int(arr["task_index"][0]), "")])[0]
        episode = Episode(
            episode_id=eid,
            states=np.zeros((L, 0)),  # no simulator states: not replayable
            actions=arr["action"],
            proprio=arr[state_key] if has_state else np.zeros((L, 8), np.float32),
            task=ep.get("icwm/task") or f"lerobot_task{int(arr['task_index'][0])}",
            instruction=instruction,
            success=bool(ep.get("icwm/success", True)),
            seed=int(ep.get("icwm/seed", ep["episode_index"])),
            source="lerobot",
            env={"replayable": False, "lerobot_repo": str(reader.root), "camera": camera},
        )
        store.write_episode(episode)
        kp = arr[kp_key].reshape(L, -1, 2) if has_kp else None
        store.write_view(eid, psi.to_dict(), psi.key, reader.frames(ep, camera), kp)
        written += 1
    print(
        f"import-lerobot: {written} episodes written, {len(done)} already present "
        f"({camera} as view {psi.key})"
    )
    return written
