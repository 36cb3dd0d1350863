"""The run records the conditions it trained under (conditions.json beside config.json)."""

import json

import numpy as np
import torch

from icwm.data.settings import record_settings
from icwm.data.store import EpisodeStore
from icwm.train.commands import run_training
from icwm.train.conditions import FIELDS, read_conditions, training_conditions
from support.tiny_real import tiny_config


def test_training_writes_the_dataset_and_model_conditions(tmp_path):
    torch.set_num_threads(1)
    cfg = tiny_config(tmp_path, "icwm", steps=2, ckpt_every=2)
    record_settings(EpisodeStore(cfg.data.path), "collect", {"layout": "disc"})
    run_dir = run_training(cfg)
    rec = read_conditions(run_dir)
    assert set(FIELDS) <= set(rec)
    assert rec["tasks"] == "reach" and rec["layout"] == "disc" and rec["env"] == "tabletop"
    assert rec["obs_mode"] == "keypoints" and rec["image_size"] == cfg.model.image_size
    assert (rec["elevation_deg"], rec["camera_distance"], rec["fovy_deg"]) == (35.0, 1.3, 45.0)
    assert rec["execute_steps"] is None and rec["n_probes"] is None  # no pipeline around it
    # a checkpoint directory of the run finds the run's file
    step = next((run_dir / "checkpoints").glob("step_*"))
    assert read_conditions(step) == rec


def test_a_pipeline_config_around_the_run_supplies_the_eval_protocol(tmp_path):
    cfg = tiny_config(tmp_path)
    out = tmp_path / "exp"
    (out / "checkpoints" / "icwm").mkdir(parents=True)
    pipeline = {"data": {"tasks": "reach_red_block", "layout": "disc", "env": "tabletop",
                         "camera_distance": 1.2, "fovy_deg": 50.0},
                "eval": {"execute_steps": 2, "n_probes": 7}}  # fmt: skip
    (out / "config.json").write_text(json.dumps(pipeline))
    rec = training_conditions(cfg, out / "checkpoints" / "icwm")
    assert rec["tasks"] == "reach_red_block"  # the pipeline's name wins over the dataset's
    assert (rec["execute_steps"], rec["n_probes"], rec["camera_distance"]) == (2, 7, 1.2)
    assert rec["elevation_deg"] == 35.0  # the pipeline's nominal camera


def test_the_pipelines_nominal_camera_wins_over_the_most_rendered_one(tmp_path):
    import dataclasses

    from icwm.envs.psi import camera_rig

    cfg = tiny_config(tmp_path)
    store = EpisodeStore(cfg.data.path)
    for eid in store.episode_ids():  # every episode also rendered at elevation 20
        for psi in camera_rig("30,60,90"):  # more views than the two at 35
            psi = dataclasses.replace(psi, camera=dataclasses.replace(psi.camera, elevation_deg=20))
            store.write_view(eid, psi.to_dict(), psi.key, keypoints=np.zeros((14, 3, 2), "f4"))
    assert training_conditions(cfg, tmp_path / "run")["elevation_deg"] == 20.0
    out = tmp_path / "exp"
    (out / "checkpoints" / "icwm").mkdir(parents=True)
    (out / "config.json").write_text(json.dumps({"data": {"tasks": "reach"}, "eval": {}}))
    assert training_conditions(cfg, out / "checkpoints" / "icwm")["elevation_deg"] == 35.0


def test_runs_without_the_file_read_as_none(tmp_path):
    assert read_conditions(tmp_path) is None
