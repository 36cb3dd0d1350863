"""Run a plan's stages in order, with its side stages (trainings, the TCP detector) in up to
``jobs`` side processes beside the main sequence.

A training on one torch thread keeps one core busy; on a 2-core machine the other would
idle through the run's longest stages. So a ``side`` stage (``icwm.pipeline.steps.Stage``)
starts in a side process as soon as the stages it ``needs`` are done, and the main process
goes on with the stages that do not need it (the evaluations of the models trained so
far); a main-sequence stage waits only for the side stages it names in its ``needs``.

Each side stage goes through its own ``StageRunner`` (the same markers, hashes and resume
as in the main sequence); a finished one is skipped without starting a process. The side
processes are spawned (not forked: the main process holds torch's thread pools) and kept
for the whole run, so what a process cached for one training (the frozen encoder's
features of the dataset, ``icwm.train.features``) serves its next ones. Their progress
bars are off (two bars on one terminal garble each other); each stage's start and finish
lines stay. A training's result does not depend on the process it ran in: the same
weights to the bit (checked on ``runs/sci-nc``'s ``mv_s0``, a fresh process against the
pipeline's). ``jobs`` 0: every stage in the main process, one after another.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
from pathlib import Path
from typing import Any

from icwm.pipeline.stages import StageRunner, StageTiming


def _quiet_pool(jobs: int) -> Any:
    """``jobs`` spawned processes whose tqdm bars are off: tqdm takes TQDM_DISABLE from the
    environment when it is imported, which a spawned process does before any initializer
    runs, so the variable is set here while they start (and put back)."""
    before = os.environ.get("TQDM_DISABLE")
    os.environ["TQDM_DISABLE"] = "1"
    try:
        return multiprocessing.get_context("spawn").Pool(jobs)
    finally:
        if before is None:
            del os.environ["TQDM_DISABLE"]
        else:
            os.environ["TQDM_DISABLE"] = before


def _run(runner: StageRunner, stage: Any) -> StageTiming:
    return runner.run(
        stage.name, stage.digest, stage.work, stage.clear, legacy_digest=stage.legacy_digest
    )


def _run_side(root: str, force: bool, stage: Any) -> StageTiming:
    """One side stage in a side process, through a runner of its own."""
    return _run(StageRunner(Path(root), force=force), stage)


def check_needs(stages: list[Any]) -> None:
    """Each stage's ``needs`` name stages earlier in the plan (so the sequential order
    already satisfies them), and each side stage pickles (its work goes to a process)."""
    seen: set[str] = set()
    for stage in stages:
        missing = [n for n in stage.needs if n not in seen]
        if missing:
            raise ValueError(f"stage {stage.name} needs {missing}, not earlier in the plan")
        seen.add(stage.name)
        if stage.side:
            try:
                pickle.dumps(stage)
            except (pickle.PicklingError, AttributeError, TypeError) as e:
                raise ValueError(
                    f"side stage {stage.name} cannot go to a side process: its work and clear "
                    f"must pickle (module-level functions under functools.partial): {e}"
                ) from None


def run_stages(stages: list[Any], runner: StageRunner, jobs: int) -> None:
    """Run ``stages`` (a plan: ``icwm.pipeline.steps.Stage``) with ``runner``;
    ``runner.timings`` ends up in plan order."""
    check_needs(stages)
    order = {s.name: i for i, s in enumerate(stages)}
    side = [s for s in stages if s.side and not runner.finished(s.name, s.digest, s.legacy_digest)]
    if jobs < 1 or not side:
        for s in stages:
            _run(runner, s)
        return

    side_names = {s.name for s in side}
    done: set[str] = set()  # every stage finished in this run (or found finished)
    pending: dict[str, Any] = {}  # side stage -> its AsyncResult
    side_timings: list[StageTiming] = []
    pool = _quiet_pool(jobs)

    def submit_ready() -> None:
        for s in side:
            if s.name not in pending and all(n in done for n in s.needs):
                runner.log(f"[{s.name}] queued for a side process ({jobs} in all)")
                args = (str(runner.dir.parent), runner.force, s)
                pending[s.name] = pool.apply_async(_run_side, args)

    def wait_for(name: str) -> None:
        if name in done or name not in side_names:
            return
        if name not in pending:
            submit_ready()
        side_timings.append(pending[name].get())  # re-raises the side process's error here
        done.add(name)
        submit_ready()

    try:
        submit_ready()
        for s in stages:
            if s.name in side_names:
                continue
            for name in s.needs:
                wait_for(name)
            _run(runner, s)
            done.add(s.name)
            submit_ready()
        for s in side:
            wait_for(s.name)
    except BaseException:
        pool.terminate()  # after an error or Ctrl-C: the side stages stay resumable
        raise
    else:
        pool.close()
    finally:
        pool.join()
    # the main runner timed its own stages; the side stages' timings join them
    runner.timings = sorted(runner.timings + side_timings, key=lambda t: order.get(t.name, -1))
