"""``icwm analyze config-change``: the camera moves in the middle of an episode.

The policy probes under the start viewpoint as usual; at ``change_step`` (the first chunk
boundary at or after it) the camera moves ``rotation_deg`` around the orbit, and the
episode goes on. Conditions, each over the same tasks, start views and initial states:

- ``no change``: the reference (the camera never moves);
- ``keep pool``: the camera moves, the policy keeps the pool probed under the old view;
- ``re-probe +k``: the policy is told of the change and re-probes ``k`` steps after it
  (k = 0: an oracle that notices at once; larger k: a slower notice);
- ``detector``: the policy notices by itself (``icwm.analysis.change_detector``: the
  prediction error of its own executed chunks against a map fitted on the pool) and
  re-probes when it fires; a fire before the change is a false alarm (re-probes anyway).

Re-probing mid-episode is the deployment's probing with the simulator state restored
afterwards (as if the arm drove back exactly), so only the context changes. Recovery is
measured as success and as steps from the change to success. MV, if given, shows what
a context-free policy loses to the move (``no change`` / ``keep pool`` only).
Episodes go to ``<out_dir>/config_change.jsonl`` (resumable; one line per episode).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from icwm.analysis.change_detector import ChangeDetector
from icwm.analysis.common import (
    EvalSettings,
    csv_text,
    md_table,
    provenance,
    resolved_settings,
    rig,
    tabletop_config,
    tasks_of,
    write_outputs,
)
from icwm.eval.stats import rate


@dataclasses.dataclass(frozen=True)
class ConfigChangeConfig:
    """Mid-episode camera move: keep the old pool vs re-probe (told after k steps, or on a
    prediction-error detector)."""

    icwm: str  # ICWM training run dir
    mv: str = ""  # MV run dir ("" to leave it out)
    out_dir: str = "runs/analysis"
    rotation_deg: float = 90.0  # how far the camera moves around the orbit
    change_step: int = 20  # env step at which it moves (next chunk boundary)
    reprobe_delays: tuple[int, ...] = (0, 10, 30)  # k of the "re-probe +k" conditions
    detector: bool = True  # include the self-noticing condition
    detector_factor: float = 3.0  # fire above factor x the pool's leave-one-out residual
    detector_patience: int = 2  # consecutive surprising chunks before it fires
    eval: EvalSettings = EvalSettings(azimuths="train", workers=1)

    def __post_init__(self) -> None:
        if self.change_step < 0 or min(self.reprobe_delays, default=0) < 0:
            raise ValueError("change_step and reprobe_delays must be >= 0")


@dataclasses.dataclass(frozen=True)
class Condition:
    name: str
    model: str  # "ICWM" | "MV"
    change: bool = True
    reprobe_after: int | None = None  # steps after the change (None: never, unless detector)
    detector: bool = False


def conditions(cfg: ConfigChangeConfig) -> list[Condition]:
    out = [Condition("no change", "ICWM", change=False), Condition("keep pool", "ICWM")]
    out += [Condition(f"re-probe +{k}", "ICWM", reprobe_after=k) for k in cfg.reprobe_delays]
    if cfg.detector:
        out.append(Condition("detector", "ICWM", detector=True))
    if cfg.mv:
        out += [Condition("no change", "MV", change=False), Condition("keep pool", "MV")]
    return out


def run_changed_episode(env, policy, cfg: ConfigChangeConfig, cond: Condition, psi,
                        init_state: int, max_steps: int, rng) -> dict:  # fmt: skip
    """One episode; returns its record (success, steps, change / re-probe / detection)."""
    n_probes = resolved_settings(cfg.eval, cfg.icwm).n_probes
    policy.reset()
    policy.reseed(rng)
    env.set_camera(psi.camera)
    obs, _ = env.reset(init_state=init_state)
    detector = None

    def probe():
        nonlocal detector
        pool = policy.probe(env, n_probes=n_probes, rng=rng)  # restores the sim state
        policy.set_context(pool)
        if cond.detector:
            detector = ChangeDetector.fit(policy, pool, cfg.detector_factor,
                                          cfg.detector_patience)  # fmt: skip
        return env.observe()

    if policy.uses_context:
        obs = probe()
    steps, changed_at, reprobes, false_alarms, detected_at = 0, None, [], 0, None
    success = bool(env.check_success())
    while not success and steps < max_steps:
        if cond.change and changed_at is None and steps >= cfg.change_step:
            env.set_camera(psi.rotated(cfg.rotation_deg).camera)
            obs, changed_at = env.observe(), steps
        due = cond.reprobe_after is not None and changed_at is not None and not reprobes
        if due and steps - changed_at >= cond.reprobe_after and policy.uses_context:
            obs = probe()
            reprobes.append(steps)
        start, executed = obs, []
        for action in policy.predict_action(obs, env.instruction):
            obs = env.step(np.clip(action, -1.0, 1.0))[0]
            executed.append(action)
            steps += 1
            success = bool(env.check_success())
            if success or steps >= max_steps:
                break
        key = "keypoints" if policy.cfg.obs_mode == "keypoints" else "image"
        full = len(executed) == policy.cfg.clip_steps
        fired = (
            detector is not None and full and not success
            and detector.update(policy, start[key], np.stack(executed), obs[key])
        )  # fmt: skip
        if fired:
            if changed_at is None:
                false_alarms += 1
            elif detected_at is None:
                detected_at = steps
            obs = probe()
            reprobes.append(steps)
    return {
        "condition": cond.name, "model": cond.model, "task": env.task,
        "azimuth_deg": psi.camera.azimuth_deg, "episode": init_state, "success": success,
        "steps": steps, "changed_at": changed_at, "reprobes": reprobes,
        "detected_at": detected_at, "false_alarms": false_alarms,
    }  # fmt: skip


def _load(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a half-written last line from an interrupted run
            break
    return out


def _append(path: Path, record: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _summary_rows(records: list[dict], conds: list[Condition]):
    md_rows, csv_rows = [], []
    for c in conds:
        mine = [r for r in records if (r["model"], r["condition"]) == (c.model, c.name)]
        r = rate(sum(x["success"] for x in mine), len(mine))
        after = [x["steps"] - x["changed_at"] for x in mine
                 if x["success"] and x["changed_at"] is not None]  # fmt: skip
        early = sum(x["success"] and x["changed_at"] is None for x in mine if c.change)
        delays = [x["detected_at"] - x["changed_at"] for x in mine if x["detected_at"] is not None]
        noticed = (f"{len(delays)}/{len(mine)}, +{np.mean(delays):.0f} steps" if delays
                   else ("0/" + str(len(mine)) if c.detector else "-"))  # fmt: skip
        alarms = sum(x["false_alarms"] for x in mine) if c.detector else "-"
        steps_after = f"{np.mean(after):.1f}" if after else "-"
        md_rows.append([c.model, c.name, r.pct_ci(), steps_after, early, noticed, alarms])
        csv_rows.append([c.model, c.name, r.successes, r.trials, steps_after, early,
                         len(delays), np.mean(delays) if delays else "", alarms])  # fmt: skip
    return md_rows, csv_rows


def config_change(cfg: ConfigChangeConfig) -> Path:
    from icwm.envs.tabletop import TabletopEnv
    from icwm.envs.tasks import get_task
    from icwm.policy.loading import load_policy

    ev, out = cfg.eval, Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "config_change.jsonl"
    records = _load(path)
    done = {(r["model"], r["condition"], r["task"], r["azimuth_deg"], r["episode"])
            for r in records}  # fmt: skip
    conds = conditions(cfg)
    policies = {"ICWM": load_policy(cfg.icwm, seed=ev.seed)}
    if cfg.mv:
        policies["MV"] = load_policy(cfg.mv, seed=ev.seed)
    ckpts = {"ICWM": cfg.icwm, "MV": cfg.mv}
    views = rig(ev, cfg.icwm)
    jobs = [(c, t, psi, e) for c in conds for t in tasks_of(ev, cfg.icwm) for psi in views
            for e in range(ev.episodes)]  # fmt: skip
    todo = [(c, t, psi, e) for c, t, psi, e in jobs
            if (c.model, c.name, t, psi.camera.azimuth_deg, e) not in done]  # fmt: skip
    envs: dict[tuple[str, str], TabletopEnv] = {}
    bar = tqdm(todo, desc="config-change", unit="ep", initial=len(jobs) - len(todo),
               total=len(jobs))  # fmt: skip
    for c, task, psi, e in bar:
        policy = policies[c.model]
        if (c.model, task) not in envs:
            envs[c.model, task] = TabletopEnv(tabletop_config(ev, ckpts[c.model], task, psi))
        rng = np.random.default_rng([ev.seed, e, int(psi.camera.azimuth_deg * 100)])
        max_steps = ev.max_steps or get_task(task).max_steps
        record = run_changed_episode(envs[c.model, task], policy, cfg, c, psi, e, max_steps, rng)
        _append(path, record)
        records.append(record)
    for env in envs.values():
        env.close()
    mine = {(c.model, c.name) for c in conds}
    records = [r for r in records if (r["model"], r["condition"]) in mine]
    md_rows, csv_rows = _summary_rows(records, conds)
    header = ["model", "condition", "success % [95% CI]", "steps change->success",
              "solved before change", "noticed (delay)", "false alarms"]  # fmt: skip
    md = [
        "## Analysis: configuration change during an episode",
        "",
        provenance({"ICWM": cfg.icwm, "MV": cfg.mv}, ev,
                   f"the camera moves {cfg.rotation_deg:g}° around the orbit at step "
                   f"{cfg.change_step} (next chunk boundary); detector: fires after "
                   f"{cfg.detector_patience} consecutive chunks above {cfg.detector_factor:g}x "
                   "the pool's leave-one-out residual; every predicted chunk is executed "
                   "whole (the detector compares a full chunk with a clip), whatever the "
                   "checkpoint's executed steps per chunk"),
        "",
        "'steps change->success': mean over successful episodes that saw the change; "
        "'solved before change': successes that ended before the camera moved (they do not "
        "test recovery); 'noticed': episodes where the detector fired after the change, "
        "and its mean delay.",
        "",
        md_table(header, md_rows),
    ]  # fmt: skip
    table = csv_text(["model", "condition", "successes", "trials", "steps_change_to_success",
                      "solved_before_change", "noticed", "notice_delay", "false_alarms"],
                     csv_rows)  # fmt: skip
    return write_outputs(out, "config_change", "\n".join(md), {"summary": table})
