"""Field markers decide what a stage's hash reads."""

import dataclasses

from icwm.eval.config import EvalConfig
from icwm.hashing import hashed_fields, unhashed_names
from icwm.train.config import TrainConfig


def test_a_speed_field_leaves_the_hash_and_a_result_field_changes_it():
    base = EvalConfig(checkpoint="runs/a")
    assert hashed_fields(dataclasses.replace(base, workers=7, out="elsewhere.jsonl")) == (
        hashed_fields(base)
    )
    assert hashed_fields(dataclasses.replace(base, episodes=3)) != hashed_fields(base)
    assert {"workers", "out", "checkpoint", "gif_episodes"} <= set(unhashed_names(EvalConfig))
    assert "workers" not in hashed_fields(base) and "episodes" in hashed_fields(base)


def test_a_renamed_field_is_hashed_by_its_old_name():
    h = hashed_fields(EvalConfig(checkpoint="runs/a", distance=1.1))
    assert h["camera_distance"] == 1.1 and "distance" not in h


def test_a_field_hashed_if_set_is_left_out_at_its_default():
    assert {"out", "tokenizer", "ckpt_every", "resume"} <= set(unhashed_names(TrainConfig))
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    assert fields["random_crop"].default == 0 and "steps" not in unhashed_names(TrainConfig)
