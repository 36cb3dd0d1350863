"""``icwm data export-lerobot``: an icwm dataset as a LeRobot v3 dataset.

Every view that all episodes have becomes a camera ``observation.images.<view>`` (H.264
video, or PNG images when frames are smaller than ``video_min_px``), keypoint views become
``observation.keypoints.<view>`` (float32 [2K], (u, v) per point), proprio is
``observation.state``. The system configuration psi of every camera is in
``meta/info.json`` under ``"icwm"``; the probe pools go to a side table
(``meta/icwm_probes``). See ``icwm.data.lerobot_format`` for the layout.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from icwm.data import lerobot_format as fmt
from icwm.data.store import DatasetError, EpisodeStore
from icwm.envs.psi import SystemConfig

ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


@dataclasses.dataclass(frozen=True)
class ExportLeRobotConfig:
    """Write an icwm dataset as a LeRobot v3 dataset (every rendered view a camera)."""

    path: str  # icwm dataset directory
    out: str  # LeRobot dataset directory to create
    fps: int = 20  # the env's control rate
    images: Literal["auto", "video", "image"] = "auto"  # auto: video from video_min_px up
    video_min_px: int = 64  # smaller frames are stored as PNG images (exact)
    crf: int = 12  # H.264 quality (lower: closer to the frames, bigger files)
    # yuv420p (LeRobot's default, plays everywhere) halves the colour resolution: on 64 px
    # renders small coloured objects bleed; yuv444p keeps full colour.
    pix_fmt: Literal["yuv420p", "yuv444p"] = "yuv420p"
    robot_type: str = "icwm_tabletop"
    probes: bool = True  # also write the probe pools (side table meta/icwm_probes)
    data_file_mb: int = 100  # start a new parquet file after this much
    video_file_mb: int = 200  # start a new mp4 after this much
    overwrite: bool = False


def view_names(psis: dict[str, SystemConfig]) -> dict[str, str]:
    """psi key -> a camera name for ``observation.images.<name>``: ``az30``, ``az22_5``; a
    view index is prepended when two views share an azimuth."""
    short = {k: f"az{p.camera.azimuth_deg:g}".replace(".", "_") for k, p in psis.items()}
    counts: dict[str, int] = {}
    for s in short.values():
        counts[s] = counts.get(s, 0) + 1
    keys = sorted(psis)
    return {k: short[k] if counts[short[k]] == 1 else f"v{keys.index(k)}_{short[k]}" for k in keys}


def _common_views(store: EpisodeStore, ids: list[str]) -> dict[str, tuple[SystemConfig, list]]:
    """psi key -> (psi, obs modes) of the views every episode has (with the same modes)."""
    common: dict[str, tuple[SystemConfig, set]] | None = None
    for eid in ids:
        here = {}
        for k in store.view_keys(eid):
            m = store.view_meta(eid, k)
            here[k] = (SystemConfig.from_dict(m["psi"]), set(m["modes"]))
        if common is None:
            common = here
        else:
            common = {k: (p, modes & here[k][1]) for k, (p, modes) in common.items() if k in here}
    out = {k: (p, sorted(m)) for k, (p, m) in (common or {}).items() if m}
    if not out:
        raise DatasetError(
            f"{store.root}: no view is rendered in every episode; render views first "
            "(icwm data render) or export a dataset whose episodes share views"
        )
    return out


class _Rolling:
    """Numbered output files of one kind, a new one once ``limit`` bytes are reached."""

    def __init__(self, limit_mb: int) -> None:
        self.limit, self.n, self.size = limit_mb * 1e6, 0, 0.0

    def add(self, nbytes: float) -> bool:
        """Count bytes of the unit about to be written; True: start the next file first."""
        roll = self.size > 0 and self.size + nbytes > self.limit
        if roll:
            self.n, self.size = self.n + 1, 0.0
        self.size += nbytes
        return roll


def export_lerobot(cfg: ExportLeRobotConfig) -> Path:
    """Write ``cfg.path`` as a LeRobot v3 dataset at ``cfg.out`` (atomically)."""
    pa, pq = fmt.import_deps()
    store = EpisodeStore(cfg.path)
    ids = store.episode_ids()
    if not ids:
        raise DatasetError(f"{store.root}: no episodes to export")
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite or choose another --out")
    views = _common_views(store, ids)
    names = view_names({k: p for k, (p, _) in views.items()})
    tmp = out.with_name(f".tmp-{out.name}.{os.getpid()}.{uuid.uuid4().hex[:6]}")
    tmp.mkdir(parents=True)
    try:
        info = _write(cfg, store, ids, views, names, tmp, pa, pq)
        if cfg.probes:
            info["icwm"]["probe_pools"] = _write_probes(store, names, tmp, pa, pq)
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
        if out.exists():
            shutil.rmtree(out)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(
        f"export-lerobot: {len(ids)} episodes, {info['total_frames']} frames, "
        f"{len(views)} cameras -> {out}"
    )
    return out


def _write(cfg, store, ids, views, names, root: Path, pa, pq) -> dict[str, Any]:
    meta0 = [store.meta(e) for e in ids]
    tasks = sorted({m["instruction"] for m in meta0})
    task_index = {t: i for i, t in enumerate(tasks)}
    shapes = {
        k: tuple(store.view_array(ids[0], k, "rgb").shape[1:])
        for k, (_, m) in views.items()
        if "rgb" in m
    }
    as_video = {
        k: cfg.images == "video" or (cfg.images == "auto" and min(s[:2]) >= cfg.video_min_px)
        for k, s in shapes.items()
    }
    cams = {k: f"observation.images.{names[k]}" for k in shapes}
    data_files, video_files = (
        _Rolling(cfg.data_file_mb),
        {k: _Rolling(cfg.video_file_mb) for k in cams},
    )
    writers: dict[str, fmt.VideoWriter] = {}
    rows: list[dict[str, Any]] = []
    episodes: list[dict[str, Any]] = []
    sampled: dict[str, list[np.ndarray]] = {k: [] for k in cams}
    columns: dict[str, list[np.ndarray]] = {"action": [], "observation.state": []}
    start = 0

    def flush_rows():
        if rows:
            path = root / fmt.DATA_PATH.format(**fmt.chunk_file(data_files.n))
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.Table.from_pylist(rows), path)
            rows.clear()

    for e, (eid, meta) in enumerate(tqdm(list(zip(ids, meta0, strict=True)), desc="export")):
        L = meta["length"]
        actions = store.read_actions(eid).astype(np.float32)
        proprio = store.read_proprio(eid).astype(np.float32)
        columns["action"].append(actions)
        columns["observation.state"].append(proprio)
        per_frame: dict[str, list] = {}
        ep_row: dict[str, Any] = {"episode_index": e, "tasks": [meta["instruction"]], "length": L}
        for k, cam in cams.items():
            frames = np.asarray(store.view_array(eid, k, "rgb")[...])
            sampled[k].append(frames[:: max(1, L // 8)])
            if as_video[k]:
                if video_files[k].add(frames.nbytes / 20) or k not in writers:
                    if k in writers:
                        writers.pop(k).close()
                    path = root / fmt.VIDEO_PATH.format(
                        video_key=cam, **fmt.chunk_file(video_files[k].n)
                    )
                    writers[k] = fmt.VideoWriter(
                        path, cfg.fps, *shapes[k][:2], cfg.crf, cfg.pix_fmt
                    )
                w = writers[k]
                ep_row.update(
                    {f"videos/{cam}/{n}": v for n, v in fmt.chunk_file(video_files[k].n).items()}
                )
                ep_row[f"videos/{cam}/from_timestamp"] = w.n / cfg.fps
                w.write(frames)
                ep_row[f"videos/{cam}/to_timestamp"] = w.n / cfg.fps
            else:
                per_frame[cam] = [{"bytes": fmt.png_bytes(f), "path": None} for f in frames]
        for k, (_, modes) in views.items():
            if "keypoints" in modes:
                kp = np.asarray(store.view_array(eid, k, "keypoints")[...], np.float32)
                key = f"observation.keypoints.{names[k]}"
                per_frame[key] = list(kp.reshape(L, -1))
                columns.setdefault(key, []).append(kp.reshape(L, -1))
        nbytes = L * 200 + sum(len(d["bytes"]) for c in cams.values() for d in per_frame.get(c, []))
        if data_files.add(nbytes):
            flush_rows()
        ep_row.update({f"data/{n}": v for n, v in fmt.chunk_file(data_files.n).items()})
        ep_row.update(dataset_from_index=start, dataset_to_index=start + L)
        ep_row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        ep_row.update(
            {
                "icwm/episode_id": eid,
                "icwm/task": meta["task"],
                "icwm/success": bool(meta["success"]),
                "icwm/seed": int(meta["seed"]),
            }
        )
        episodes.append(ep_row)
        for t in range(L):
            row = {
                "action": actions[t].tolist(),
                "observation.state": proprio[t].tolist(),
                "timestamp": np.float32(t / cfg.fps).item(),
                "frame_index": t,
                "episode_index": e,
                "index": start + t,
                "task_index": task_index[meta["instruction"]],
            }
            row.update(
                {
                    c: v[t] if not isinstance(v[t], np.ndarray) else v[t].tolist()
                    for c, v in per_frame.items()
                }
            )
            rows.append(row)
        start += L
    flush_rows()
    for w in writers.values():
        w.close()
    ep_path = root / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), ep_path)
    fmt.write_tasks(pq, pa, root / "meta" / "tasks.parquet", tasks)

    stats = {k: fmt.feature_stats(np.concatenate(v)) for k, v in columns.items()}
    for k, cam in cams.items():
        stats[cam] = fmt.image_stats(np.concatenate(sampled[k]))
    idx = np.arange(start)
    stats["index"] = fmt.feature_stats(idx[:, None])
    stats["frame_index"] = fmt.feature_stats(
        np.concatenate([np.arange(m["length"]) for m in meta0])[:, None]
    )
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))

    features: dict[str, Any] = {
        "action": {"dtype": "float32", "shape": [7], "names": ACTION_NAMES},
        "observation.state": {
            "dtype": "float32",
            "shape": [int(columns["observation.state"][0].shape[1])],
            "names": None,
        },
    }
    for k, cam in cams.items():
        h, w, c = shapes[k]
        feat = {
            "dtype": "video" if as_video[k] else "image",
            "shape": [h, w, c],
            "names": ["height", "width", "channels"],
        }
        if as_video[k]:
            feat["info"] = {
                "video.height": h,
                "video.width": w,
                "video.codec": "h264",
                "video.pix_fmt": cfg.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": cfg.fps,
                "video.channels": c,
                "has_audio": False,
            }
        features[cam] = feat
    for k, (_, modes) in views.items():
        if "keypoints" in modes:
            kk = store.view_array(ids[0], k, "keypoints").shape[1]
            features[f"observation.keypoints.{names[k]}"] = {
                "dtype": "float32",
                "shape": [2 * kk],
                "names": None,
            }
    for name, dtype in (
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ):
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    return {
        "codebase_version": fmt.CODEBASE_VERSION,
        "robot_type": cfg.robot_type,
        "total_episodes": len(ids),
        "total_frames": start,
        "total_tasks": len(tasks),
        "chunks_size": fmt.CHUNKS_SIZE,
        "data_files_size_in_mb": cfg.data_file_mb,
        "video_files_size_in_mb": cfg.video_file_mb,
        "fps": cfg.fps,
        "splits": {"train": f"0:{len(ids)}"},
        "data_path": fmt.DATA_PATH,
        "video_path": fmt.VIDEO_PATH if any(as_video.values()) else None,
        "features": features,
        "icwm": {
            "source": str(store.root),
            "views": {
                names[k]: {"psi_key": k, "psi": p.to_dict(), "modes": m, "feature": cams.get(k)}
                for k, (p, m) in views.items()
            },
            "note": "psi: the system configuration (camera, morphology) of each view",
        },
    }


def _write_probes(store: EpisodeStore, names: dict[str, str], root: Path, pa, pq) -> list:
    """meta/icwm_probes/<strategy>/<view>.parquet: one row per clip (actions [k*7], start
    and end frames as PNG and/or keypoints [2K])."""
    pools = []
    for strategy in store.probe_strategies():
        keys = store.probe_keys(strategy)
        psis = {
            k: SystemConfig.from_dict(store.read_probes(strategy, k, _mode(store, strategy, k)).psi)
            for k in keys
        }
        extra = view_names(psis)
        for k in keys:
            modes = json.loads((store.probe_dir(strategy, k) / "meta.json").read_text())["modes"]
            name = names.get(k, extra[k])
            cols: dict[str, list] = {}
            for mode in modes:
                pool = store.read_probes(strategy, k, mode)
                cols["actions"] = [a.reshape(-1).tolist() for a in pool.actions]
                if mode == "rgb":
                    cols["start_image"] = [fmt.png_bytes(x) for x in pool.start_obs]
                    cols["end_image"] = [fmt.png_bytes(x) for x in pool.end_obs]
                else:
                    cols["start_keypoints"] = [x.reshape(-1).tolist() for x in pool.start_obs]
                    cols["end_keypoints"] = [x.reshape(-1).tolist() for x in pool.end_obs]
            n = len(cols["actions"])
            cols["clip_index"] = list(range(n))
            rel = f"{fmt.PROBES_DIR}/{strategy}/{name}.parquet"
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(cols), root / rel)
            pools.append(
                {
                    "strategy": strategy,
                    "view": name,
                    "psi_key": k,
                    "psi": psis[k].to_dict(),
                    "path": rel,
                    "n_clips": n,
                    "modes": modes,
                    "clip_steps": len(cols["actions"][0]) // 7 if n else 0,
                }
            )
    return pools


def _mode(store: EpisodeStore, strategy: str, key: str) -> str:
    return json.loads((store.probe_dir(strategy, key) / "meta.json").read_text())["modes"][0]
