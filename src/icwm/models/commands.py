"""``icwm bench latency``: ms per inference step for MV and ICWM, with and without the cache.

One inference step = encode the query observation and greedily generate one action chunk
(a fixed number of ids, so every mode does the same decoding work). Modes:

- ``mv``: no context.
- ``icwm N=k uncached``: the k clips' images and the transformer prefix are recomputed at
  every step (what a plain implementation pays; the paper's 1.65x overhead).
- ``icwm N=k hold``: one sample of k clips held for the episode; its key/value prefix is
  computed once (``encode_context``) and reused.
- ``icwm N=k resample``: the paper's context policy, k clips drawn from a 20-clip probe pool
  at every step; the pool is encoded once and ``ContextCache.select`` gathers the clips'
  key/values (possible because context tokens attend only within their clip).

Modes are interleaved round by round and the median is reported, because the machine's
cores are shared and load changes over a run.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np
import torch

from icwm.models import ModelConfig, build_model
from icwm.models.small_config import SmallBackboneConfig
from icwm.models.uniform import UniformTokenizer
from icwm.types import ObsMode


@dataclasses.dataclass(frozen=True)
class BenchLatencyConfig:
    obs_mode: ObsMode = "rgb"
    image_size: int = 64
    d_model: int = 128
    n_layer: int = 4
    n_head: int = 4
    tokens_per_image: int = 1
    chunk: int = 5
    action_ids: int = 12  # ids generated per step (a FAST-sized 5x7 chunk)
    contexts: tuple[int, ...] = (3, 5)
    pool_size: int = 20
    rounds: int = 30
    warmup: int = 3
    threads: int = 1
    seed: int = 0


def _obs(cfg: BenchLatencyConfig, rng: np.random.Generator, *shape: int) -> np.ndarray:
    if cfg.obs_mode == "rgb":
        return rng.integers(0, 256, (*shape, 3, cfg.image_size, cfg.image_size), dtype=np.uint8)
    return rng.uniform(-1, 1, (*shape, 4, 2)).astype(np.float32)


def bench_latency(cfg: BenchLatencyConfig) -> dict[str, float]:
    """Print ms per inference step for each mode and its ratio to MV; return the medians."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    tokenizer = UniformTokenizer(cfg.chunk)
    model_cfg = ModelConfig(
        variant="icwm",
        obs_mode=cfg.obs_mode,
        image_size=cfg.image_size,
        n_keypoints=4,
        chunk=cfg.chunk,
        small=SmallBackboneConfig(
            d_model=cfg.d_model,
            n_layer=cfg.n_layer,
            n_head=cfg.n_head,
            tokens_per_image=cfg.tokens_per_image,
        ),
        max_action_tokens=max(cfg.action_ids, 7 * cfg.chunk),
    )
    icwm = build_model(model_cfg, tokenizer).eval()
    mv = build_model(dataclasses.replace(model_cfg, variant="mv"), tokenizer).eval()
    mv.load_state_dict(icwm.state_dict())  # same weights: only the context differs
    query = {"query_obs": _obs(cfg, rng, 1), "instruction": ["reach the red block"]}
    pool = {
        "context_start": _obs(cfg, rng, 1, cfg.pool_size),
        "context_actions": rng.uniform(-1, 1, (1, cfg.pool_size, 5, 7)).astype(np.float32),
        "context_end": _obs(cfg, rng, 1, cfg.pool_size),
    }

    def generate(model, batch, cache=None):
        model.generate(batch, cache, max_new_tokens=cfg.action_ids, min_new_tokens=cfg.action_ids)

    with torch.no_grad():
        pool_cache = icwm.encode_context(pool)
        steps = {"mv": lambda: generate(mv, query)}
        for n in cfg.contexts:
            sample = {k: v[:, :n] for k, v in pool.items()}
            held = icwm.encode_context(sample)

            def uncached(sample=sample):
                generate(icwm, {**query, **sample})

            def resample(n=n):
                pick = torch.as_tensor(rng.choice(cfg.pool_size, n, replace=False))
                generate(icwm, query, pool_cache.select(pick))

            steps[f"icwm N={n} uncached"] = uncached
            steps[f"icwm N={n} hold"] = lambda held=held: generate(icwm, query, held)
            steps[f"icwm N={n} resample"] = resample
        times: dict[str, list[float]] = {name: [] for name in steps}
        for r in range(cfg.warmup + cfg.rounds):
            for name, step in steps.items():
                start = time.perf_counter()
                step()
                if r >= cfg.warmup:
                    times[name].append(1000 * (time.perf_counter() - start))
    medians = {name: statistics.median(t) for name, t in times.items()}
    params = sum(p.numel() for p in icwm.parameters())
    print(
        f"latency per inference step ({cfg.obs_mode} {cfg.image_size}px, {params / 1e6:.2f}M "
        f"params, {cfg.action_ids} ids/step, {cfg.threads} thread(s), median of {cfg.rounds})"
    )
    for name, ms in medians.items():
        print(f"  {name:<22} {ms:8.2f} ms   {ms / medians['mv']:.2f}x MV")
    return medians
