"""icwm.train: fit a model (``icwm.models``) on a dataset (``icwm.data``).

``commands.run_training`` builds tokenizer, dataset and model from a ``TrainConfig`` and runs
``loop.fit`` (accelerate; exact resume from ``checkpoint``). Around it: ``batches`` (the
seeded sample stream, shared context pools, ray maps), ``features`` (a frozen encoder's
features as their own sample keys, computed once), ``augment`` (random crops), ``pretrain``
(the RGB encoder regressing rendered keypoints) and ``synthetic`` (a MuJoCo-free reach task
for model tests). May import envs, data, tokenizers and models; not policy, eval or serve.
"""
