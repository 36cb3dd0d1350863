"""``icwm eval --executor ray``: every episode one Ray task, on this machine or a cluster.

The driver (this process) stays the only writer of the JSON-lines results file, exactly
as with the local process pool (``icwm.eval.harness``): it submits the episodes that the
file does not hold yet, at most two per CPU of the cluster at a time, and appends each
record as it comes back, so resume, the progress bar and the summary are the same code.
A Ray worker process receives the EvalConfig (its ``backend`` a frozen config that builds
the envs) and keeps its backend, policy and current env between tasks (consecutive specs
usually share task and view). Crash isolation: an episode whose worker process dies
(segfault, out of memory) is recorded as a failed episode and is not retried
(``max_retries=0``), so only that episode is lost; a Python error inside an episode is
already a failed record, as locally.

``ray_address``: "" starts a local Ray with ``workers`` CPUs (0: all cores) and stops it
afterwards; "auto" (or ``ray://host:10001``) joins a running cluster, where every node
needs icwm installed (see docs/ecosystem.md). Optional extra: ``pip install -e '.[ray]'``.
"""

from __future__ import annotations

from typing import Any

from icwm.eval.config import EvalConfig
from icwm.eval.rollout import EpisodeSpec

# Per Ray worker process: ((cfg, info), harness._Worker) of the last evaluation served.
_CACHED: tuple[Any, Any] | None = None


def _episode(cfg: EvalConfig, info: Any, spec: EpisodeSpec):
    """One episode inside a Ray worker -> EpisodeRecord (the body of the Ray task)."""
    global _CACHED
    from icwm.eval import harness

    if _CACHED is None or _CACHED[0] != (cfg, info):
        policy = None
        if cfg.policy == "model":
            import ray
            import torch

            torch.set_num_threads(cfg.threads_per_worker)
            if ray.get_gpu_ids():  # this task was given (a share of) a GPU: run the policy there
                backend = harness.load_backend(cfg.backend)
                policy = harness.build_policy(cfg, backend, device="cuda")
        if _CACHED is not None and getattr(_CACHED[1].env, "close", None):
            _CACHED[1].env.close()
        _CACHED = None
        _CACHED = ((cfg, info), harness._Worker(cfg, info, policy))
    return _CACHED[1].run(spec)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ImportError(
            "--executor ray needs Ray: pip install -e '.[ray]' (or use --executor local)"
        ) from None
    return ray


def run_ray(cfg: EvalConfig, info: Any, todo: list[EpisodeSpec], on_record) -> None:
    """Run ``todo`` as Ray tasks; ``on_record(record)`` is called in this process for each
    finished episode, in completion order."""
    from icwm.eval.harness import _crash_record

    ray = _import_ray()
    started = False
    in_flight: dict[Any, EpisodeSpec] = {}
    if not ray.is_initialized():
        if cfg.ray_address:
            ray.init(address=cfg.ray_address)
        else:
            ray.init(num_cpus=cfg.workers or None, include_dashboard=False)
        started = True
    try:
        task = ray.remote(_episode).options(
            num_cpus=cfg.ray_cpus_per_episode,
            num_gpus=cfg.ray_gpus_per_episode,
            max_retries=0,
        )
        window = max(1, 2 * int(ray.cluster_resources().get("CPU", 1)))
        args = ray.put(cfg), ray.put(info)
        queue = list(reversed(todo))
        while queue or in_flight:
            while queue and len(in_flight) < window:
                spec = queue.pop()
                in_flight[task.remote(*args, spec)] = spec
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                spec = in_flight.pop(ref)
                try:
                    record = ray.get(ref)
                except ray.exceptions.WorkerCrashedError:
                    record = _crash_record(
                        cfg, info, spec,
                        "worker process died (exit without a Python error: segfault or "
                        "out of memory?)",
                    )  # fmt: skip
                except ray.exceptions.RayError as e:  # e.g. the worker could not build the env
                    why = str(e).strip().splitlines()
                    record = _crash_record(cfg, info, spec, f"ray task failed: {why[-1][:500]}")
                on_record(record)
    except BaseException:  # ^C or a failing write: stop what is still running
        for ref in in_flight:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
