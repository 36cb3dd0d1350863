"""LeRobot v3 export / import: read the export back (pyarrow, PyAV) and compare with the
store; import an export as single-view training data (round trip)."""

import json
import warnings

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="pip install -e '.[lerobot]'")
pytest.importorskip("av", reason="pip install -e '.[lerobot]'")
import pyarrow.parquet as pq  # noqa: E402

from icwm import cli  # noqa: E402
from icwm.data.dataset import DatasetConfig, DemoDataset  # noqa: E402
from icwm.data.lerobot_export import ExportLeRobotConfig, export_lerobot  # noqa: E402
from icwm.data.lerobot_format import png_decode  # noqa: E402
from icwm.data.lerobot_import import ImportLeRobotConfig, LeRobotReader, import_lerobot  # noqa: E402
from icwm.data.store import EpisodeStore, validate  # noqa: E402
from icwm.envs.psi import SystemConfig  # noqa: E402
from icwm.types import ClipPool  # noqa: E402


def smooth_frames(view: int, episode: int, length: int, size: int = 64) -> np.ndarray:
    """uint8 [L, S, S, 3]: a gradient that moves with t (what H.264 keeps well)."""
    y, x = np.mgrid[0:size, 0:size]
    t = np.arange(length)[:, None, None]
    r = 128 + 100 * np.sin((x + 3 * t) / 9.0 + view)
    g = 128 + 100 * np.cos((y - 2 * t) / 11.0 + episode)
    b = np.broadcast_to(40 + 2 * x + 0 * t, r.shape)
    return np.stack([r, g, b], -1).clip(0, 255).astype(np.uint8)


def test_export_images_reads_back_exactly(small_store, tmp_path):
    store, rig = small_store
    pool = ClipPool(np.full((6, 8, 8, 3), 9, np.uint8), np.ones((6, 5, 7), np.float32) / 2,
                    np.full((6, 8, 8, 3), 3, np.uint8), rig[1].to_dict())  # fmt: skip
    store.write_probes("random", rig[1].key, {"rgb": pool})
    out = tmp_path / "lr"
    cli.main(["data", "export-lerobot", "--path", str(store.root), "--out", str(out)])
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3
    assert info["total_frames"] == 12 + 9 + 15 and info["video_path"] is None
    cams = [k for k, f in info["features"].items() if f["dtype"] == "image"]
    assert cams == ["observation.images.az30", "observation.images.az60",
                    "observation.images.az210", "observation.images.az240"]  # fmt: skip
    views = info["icwm"]["views"]
    assert [SystemConfig.from_dict(views[c.split(".")[-1]]["psi"]) for c in cams] == rig
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert data["index"] == list(range(36))
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for e, eid in enumerate(store.episode_ids()):
        row = eps[e]
        sl = slice(row["dataset_from_index"], row["dataset_to_index"])
        assert row["icwm/episode_id"] == eid and row["length"] == sl.stop - sl.start
        np.testing.assert_array_equal(np.array(data["action"][sl], np.float32),
                                      store.read_actions(eid))  # fmt: skip
        assert data["frame_index"][sl] == list(range(row["length"]))
        assert set(data["episode_index"][sl]) == {e}
        for v, psi in enumerate(rig):
            got = np.stack([png_decode(c["bytes"]) for c in data[cams[v]][sl]])
            np.testing.assert_array_equal(got, store.view_array(eid, psi.key, "rgb")[...])
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pydict()
    assert sorted(tasks["task"]) == sorted(
        store.meta(e)["instruction"] for e in store.episode_ids()
    )
    assert [tasks["task"][i] for i in data["task_index"][:1]] == eps[0]["tasks"]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    all_actions = np.concatenate([store.read_actions(e) for e in store.episode_ids()])
    np.testing.assert_allclose(stats["action"]["mean"], all_actions.mean(0), rtol=1e-5)
    frames = np.concatenate(
        [store.view_array(e, rig[0].key, "rgb")[...] for e in store.episode_ids()]
    )
    np.testing.assert_allclose(np.ravel(stats["observation.images.az30"]["max"]),
                               frames.reshape(-1, 3).max(0) / 255)  # fmt: skip
    assert np.array(stats["observation.images.az30"]["mean"]).shape == (3, 1, 1)
    (probe,) = info["icwm"]["probe_pools"]
    assert probe["view"] == "az60" and probe["n_clips"] == 6 and probe["clip_steps"] == 5
    table = pq.read_table(out / probe["path"]).to_pydict()
    assert np.allclose(table["actions"], 0.5) and len(table["start_image"]) == 6
    with pytest.raises(FileExistsError, match="--overwrite"):
        export_lerobot(ExportLeRobotConfig(path=str(store.root), out=str(out)))


def _video_store(make_store, root, lengths=(30, 17)):
    import shutil

    store, rig = make_store(root, azimuths=(45.0, 135.0), lengths=lengths)
    for e, eid in enumerate(store.episode_ids()):  # replace the 8 px views by 64 px ones
        L = store.meta(eid)["length"]
        for v, psi in enumerate(rig):
            shutil.rmtree(store.view_dir(eid, psi.key))
            store.write_view(eid, psi.to_dict(), psi.key, smooth_frames(v, e, L))
    return store, rig


@pytest.mark.parametrize(("pix_fmt", "tolerance"), [("yuv420p", 3.0), ("yuv444p", 2.0)])
def test_export_video_decodes_within_tolerance_and_imports_back(
    tmp_path, store_factory, pix_fmt, tolerance
):
    store, rig = _video_store(store_factory, tmp_path / "ds")
    out = tmp_path / "lr"
    export_lerobot(ExportLeRobotConfig(path=str(store.root), out=str(out), pix_fmt=pix_fmt))
    info = json.loads((out / "meta" / "info.json").read_text())
    feat = info["features"]["observation.images.az135"]
    assert feat["dtype"] == "video" and feat["info"]["video.codec"] == "h264"
    assert feat["info"]["video.pix_fmt"] == pix_fmt
    assert (out / "videos" / "observation.images.az135" / "chunk-000" / "file-000.mp4").is_file()
    reader = LeRobotReader(out)
    for e, eid in enumerate(store.episode_ids()):
        for v, psi in enumerate(rig):
            got = reader.frames(reader.episodes[e], f"observation.images.az{int(45 + 90 * v)}")
            want = store.view_array(eid, psi.key, "rgb")[...].astype(int)
            err = np.abs(got.astype(int) - want).mean()
            assert err < tolerance, (eid, psi.key, err)  # H.264: lossy but close
            other = smooth_frames(1 - v, 1 - e, len(want)).astype(int)
            assert np.abs(got.astype(int) - other).mean() > 10 * err  # and not any frames

    back = tmp_path / "back"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        n = import_lerobot(ImportLeRobotConfig(repo_dir=str(out), out=str(back),
                                               camera="observation.images.az135"))  # fmt: skip
    assert n == 2 and any("cannot be replayed" in str(w.message) for w in caught)
    validate(back)
    imported = EpisodeStore(back)
    assert imported.episode_ids() == store.episode_ids() and imported.all_view_keys() == [
        rig[1].key
    ]
    for eid in store.episode_ids():
        np.testing.assert_array_equal(imported.read_actions(eid), store.read_actions(eid))
        np.testing.assert_array_equal(imported.read_proprio(eid), store.read_proprio(eid))
        assert imported.read_episode(eid).states.shape[1] == 0
    assert import_lerobot(ImportLeRobotConfig(repo_dir=str(out), out=str(back))) == 0  # resumes
    # usable as the single-view MV reference (MV on azimuth 135 only)
    ds = DemoDataset(DatasetConfig(path=str(back), n_context=0, single_view=135.0, chunk=5))
    sample = ds[3]
    assert len(ds) == 30 + 17 and tuple(sample["query_obs"].shape) == (3, 64, 64)
    with pytest.raises(ValueError, match="valid: observation.images.az45"):
        import_lerobot(ImportLeRobotConfig(repo_dir=str(out), out=str(back), camera="nope"))


def test_import_rejects_other_versions(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(ValueError, match="v3"):
        LeRobotReader(tmp_path)
