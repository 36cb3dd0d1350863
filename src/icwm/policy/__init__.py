"""Policies: active probing at test time, then acting with the probe clips in context.

``base.Policy`` is the one contract the harness (``icwm.eval.rollout``) and the server
(``icwm.serve.session``) call: ``predict_action`` and ``metadata`` are required, every
other hook (``reset``, ``set_context``, ``reseed``, ``bind``, ``set_system``, ``fork``,
``probe``, ``uses_context``, ``decode_failures``) has a default. ``icwm_policy.ModelPolicy``
wraps a trained ActionModel and its action tokenizer; ``expert.ExpertPolicy`` the scripted
expert; ``loading.load_policy`` builds a ModelPolicy from a checkpoint.
"""
