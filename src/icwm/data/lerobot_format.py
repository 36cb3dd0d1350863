"""What the LeRobot v3 dataset layout needs, shared by export and import (pyarrow, PyAV).

Layout (``codebase_version`` "v3.0")::

    meta/info.json                 schema (features), fps, path templates, totals; icwm adds
                                   "icwm": views (psi of every camera), probe pools, source
    meta/stats.json                per feature min / max / mean / std / count
    meta/tasks.parquet             task (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, where
                                   its rows and video frames are
    data/chunk-000/file-000.parquet            one row per frame (many episodes a file)
    videos/<key>/chunk-000/file-000.mp4        frames of many episodes, one file per camera
    meta/icwm_probes/<strategy>/<view>.parquet icwm's probe pools (a side table LeRobot
                                   ignores): one row per clip

lerobot itself cannot be installed beside icwm (it pins older torch / numpy and a newer
Python), so both directions are written against the layout with pyarrow and PyAV.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
PROBES_DIR = "meta/icwm_probes"
VIDEO_CODEC, PIX_FMT = "libx264", "yuv420p"


def import_deps():
    """(pyarrow, pyarrow.parquet), or an ImportError naming the extra."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError(
            "LeRobot export/import needs pyarrow and PyAV: pip install -e '.[lerobot]'"
        ) from None
    return pa, pq


def chunk_file(n: int) -> dict[str, int]:
    """The n-th file of a kind -> its chunk and file index."""
    return {"chunk_index": n // CHUNKS_SIZE, "file_index": n % CHUNKS_SIZE}


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def png_decode(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def feature_stats(x: np.ndarray) -> dict[str, list]:
    """x [N, D] -> LeRobot's per-feature stats (lists, so JSON)."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    return {
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "count": [len(x)],
    }


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """frames uint8 [N, H, W, 3] -> per-channel stats in [0, 1], shaped [3, 1, 1]."""
    x = np.asarray(frames, dtype=np.float64) / 255.0
    per = x.reshape(-1, 3)

    def c11(v):
        return [[[float(c)]] for c in v]

    return {
        "min": c11(per.min(0)),
        "max": c11(per.max(0)),
        "mean": c11(per.mean(0)),
        "std": c11(per.std(0)),
        "count": [len(frames)],
    }


class VideoWriter:
    """Frames of many episodes into one mp4 (H.264, one frame per 1/fps)."""

    def __init__(
        self, path: Path, fps: int, height: int, width: int, crf: int, pix_fmt: str = PIX_FMT
    ) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.n = path, 0
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream(VIDEO_CODEC, rate=fps)
        self.stream.width, self.stream.height = width, height
        self.stream.pix_fmt = pix_fmt
        self.stream.options = {"crf": str(crf), "g": "2"}

    def write(self, frames: np.ndarray) -> None:
        import av

        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.n
            self.n += 1
            for packet in self.stream.encode(frame):
                self.container.mux(packet)

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def decode_video(path: Path) -> np.ndarray:
    """Every frame of an mp4 -> uint8 [N, H, W, 3], in presentation order."""
    import av

    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)


def write_tasks(pq, pa, path: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet: columns task_index, task; pandas metadata makes ``task`` the
    index, as LeRobot's writer leaves it (a pandas reader gets the same frame)."""
    table = pa.table(
        {
            "task_index": pa.array(range(len(tasks)), pa.int64()),
            "task": pa.array(tasks, pa.string()),
        }
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],  # fmt: skip
        "creator": {"library": "icwm"},
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def read_info(root: Path) -> dict[str, Any]:
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    info = json.loads(path.read_text())
    version = str(info.get("codebase_version", ""))
    if not version.startswith("v3"):
        raise ValueError(
            f"{path}: codebase_version {version!r}; this reader handles LeRobot v3.x datasets "
            "(convert older ones with lerobot's convert_dataset_v21_to_v30)"
        )
    return info
