"""Inference for all sessions on one thread, batching the calls that arrive together.

Sessions turn an ``infer`` request into an ``InferCall`` (their own policy copy, the checked
observation); ``InferenceRunner`` runs the calls queued at that moment (up to ``max_batch``;
while fewer than the last batch's size are queued it waits up to ``window_ms`` for the
rest) as one model forward pass where it can:

- a ``ModelPolicy`` whose context is a ``ContextCache`` (the small backbone): each session's
  N clips are drawn from its own pool with its own RNG, exactly as ``predict_action`` does,
  the rows are stacked (queries [B, ...], caches [B, N, ...]) and ``model.generate`` runs
  once; every row is decoded by its own policy;
- anything else (the echo policy, a Qwen backbone, a row without a cached context): one
  ``predict_action`` per call, still one at a time.

Greedy decoding per row is independent of the other rows, so a batched chunk equals the
unbatched one (up to float summation order). The runner holds the model lock while it runs,
so ``set_context`` / ``reset`` calls from sessions never overlap a forward pass.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import logging
import queue
import threading
import time
from typing import Any

import numpy as np

log = logging.getLogger("icwm.serve")


@dataclasses.dataclass
class InferCall:
    """One session's checked ``infer``: run ``policy`` on ``obs``; ``timing`` gains
    queue_ms / infer_ms / batch on the way."""

    policy: Any
    obs: dict[str, np.ndarray]
    instruction: str
    action_dim: int
    timing: dict[str, float]
    future: concurrent.futures.Future = dataclasses.field(default_factory=concurrent.futures.Future)
    submitted: float = 0.0

    def reply(self, actions: Any) -> dict[str, Any]:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2 or actions.shape[1] != self.action_dim:
            raise RuntimeError(
                f"policy returned actions of shape {actions.shape}, expected [T, {self.action_dim}]"
            )
        return {"type": "actions", "actions": actions, "timing": self.timing}


def _model_row(policy: Any, obs: dict[str, np.ndarray], instruction: str):
    """(batch row, context cache) as ``ModelPolicy.predict_action`` builds them (this
    draws the step's clips with the session's RNG), or None, before drawing, for a policy
    whose calls cannot join a batch."""
    from icwm.models.small import SmallICWM
    from icwm.policy.icwm_policy import ModelPolicy

    if type(policy) is not ModelPolicy or not isinstance(policy.model, SmallICWM):
        return None
    try:  # the query is checked (ValueError) before any clips are drawn
        return policy.step_inputs(obs, instruction)
    except ValueError:
        return None  # predict_action names the problem


def _cat_caches(caches: list[Any]):
    """Batch-1 ContextCaches -> one [B, ...] cache; ValueError if they do not stack."""
    import torch

    from icwm.models.cache import ContextCache

    if all(c is None for c in caches):
        return None
    if not all(isinstance(c, ContextCache) for c in caches):
        raise ValueError("some rows have a cache and some not")
    if len({(c.clip_tokens.shape, c.kv is None, c.per_clip) for c in caches}) != 1:
        raise ValueError("the caches differ in shape")
    kv = None
    if caches[0].kv is not None:
        kv = [
            (torch.cat([c.kv[i][0] for c in caches]), torch.cat([c.kv[i][1] for c in caches]))
            for i in range(len(caches[0].kv))
        ]
    return ContextCache(
        torch.cat([c.clip_tokens for c in caches]),
        torch.cat([c.clip_valid for c in caches]),
        kv,
        caches[0].per_clip,
    )


def _collate(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch-1 rows -> one batch: tensors concatenated on dim 0, instructions listed."""
    import torch

    if len({tuple(sorted(r)) for r in rows}) != 1:
        raise ValueError("the rows have different fields")
    shapes = {k: {tuple(r[k].shape[1:]) for r in rows} for k in rows[0] if k != "instruction"}
    if any(len(v) != 1 for v in shapes.values()):
        raise ValueError("the rows differ in shape")
    batch = {k: torch.cat([r[k] for r in rows]) for k in shapes}
    batch["instruction"] = [i for r in rows for i in r["instruction"]]
    return batch


def predict_batch(calls: list[InferCall]) -> list[np.ndarray] | None:
    """One forward pass for ``calls`` (ModelPolicy forks of one small model), or None when
    the first call cannot be batched (then no RNG has moved). Rows that were drawn but do
    not stack run one by one with the clips they drew."""
    from icwm.policy.icwm_policy import ModelPolicy, frame_azimuth

    if len(calls) < 2 or not all(isinstance(c.policy, ModelPolicy) for c in calls):
        return None
    if len({id(c.policy.model) for c in calls}) != 1:
        return None
    rows = []
    for c in calls:
        row = _model_row(c.policy, c.obs, c.instruction)
        if row is None:
            return None if not rows else _finish_alone(calls, rows)
        rows.append(row)
    try:
        cache = _cat_caches([cache for _, cache in rows])
        batch = _collate([row for row, _ in rows])
    except ValueError:
        return _finish_alone(calls, rows)
    extras: dict = {}
    ids = calls[0].policy.model.generate(batch, context_cache=cache, extras=extras)
    return [
        c.policy._decode(row_ids, frame_azimuth(extras, i))
        for i, (c, row_ids) in enumerate(zip(calls, ids, strict=True))
    ]


def _finish_alone(calls: list[InferCall], rows: list[tuple]) -> list[np.ndarray]:
    """Rows already drawn (their RNG moved) run one by one with the clips they drew; the
    rest through ``predict_action``."""
    from icwm.policy.icwm_policy import frame_azimuth

    out = []
    for i, c in enumerate(calls):
        if i < len(rows):
            row, cache = rows[i]
            extras: dict = {}
            ids = c.policy.model.generate(row, context_cache=cache, extras=extras)[0]
            out.append(c.policy._decode(ids, frame_azimuth(extras, 0)))
        else:
            out.append(c.policy.predict_action(c.obs, c.instruction))
    return out


class InferenceRunner:
    """One thread that runs queued InferCalls, up to ``max_batch`` per forward pass."""

    def __init__(self, lock: Any = None, max_batch: int = 16, window_ms: float = 20.0):
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.max_batch, self.window_s = max_batch, window_ms / 1e3
        self._lock = lock if lock is not None else contextlib.nullcontext()
        self._queue: queue.SimpleQueue[InferCall | None] = queue.SimpleQueue()
        self.batches: list[int] = []  # sizes of the recent batches (stats, tests)
        self._last = 1  # size of the last batch
        self._thread = threading.Thread(target=self._loop, name="icwm-infer", daemon=True)
        self._thread.start()

    def submit(self, call: InferCall) -> concurrent.futures.Future:
        call.submitted = time.perf_counter()
        self._queue.put(call)
        return call.future

    def close(self) -> None:
        self._queue.put(None)

    def _take(self) -> tuple[list[InferCall], bool]:
        """The next batch: every queued call, and while fewer than the last batch had
        arrived, more for up to ``window_ms`` (the sessions of the last batch are on their
        way back; a lone session never waits)."""
        first = self._queue.get()
        if first is None:
            return [], True
        calls, deadline = [first], time.perf_counter() + self.window_s
        target = min(self.max_batch, self._last)
        while len(calls) < self.max_batch:
            try:
                wait = deadline - time.perf_counter() if len(calls) < target else 0.0
                c = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if c is None:
                return calls, True
            calls.append(c)
        self._last = len(calls)
        return calls, False

    def _loop(self) -> None:
        stop = False
        while not stop:
            calls, stop = self._take()
            calls = [c for c in calls if c.future.set_running_or_notify_cancel()]
            if calls:
                self._run(calls)

    def _run(self, calls: list[InferCall]) -> None:
        t0 = time.perf_counter()
        for c in calls:
            c.timing["queue_ms"] = (t0 - c.submitted) * 1e3
            c.timing["batch"] = len(calls)
        with self._lock:
            try:
                results = predict_batch(calls) if len(calls) > 1 else None
            except Exception:  # a batch failure: every call runs (and fails) alone
                log.exception("batched inference failed; running the calls one by one")
                results = None
            if results is None:
                results = []
                for c in calls:
                    try:
                        results.append(c.policy.predict_action(c.obs, c.instruction))
                    except Exception as e:
                        results.append(e)
        ms = (time.perf_counter() - t0) * 1e3
        self.batches = [*self.batches[-999:], len(calls)]
        for c, r in zip(calls, results, strict=True):
            c.timing["infer_ms"] = ms
            if isinstance(r, BaseException):
                c.future.set_exception(r)
            else:
                try:
                    c.future.set_result(c.reply(r))
                except Exception as e:
                    c.future.set_exception(e)
