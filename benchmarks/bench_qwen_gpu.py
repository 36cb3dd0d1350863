"""Inference latency of the Qwen2.5-VL backbone: ms per inference step (one action chunk:
prefill + greedy decoding) for MV and ICWM with N=3 and N=5 clips, with and without the
context key/value prefix cache, at the paper's image size (224 px): uncached, a sample of
N clips held for the episode (its prefix cached), and N clips resampled from a 20-clip probe
pool at every step (the paper's deployment). ``--windows`` also times ICWM with parallel clip
windows (QwenConfig.clip_windows="parallel"): each pool clip's key/values are computed once
and a resampled step concatenates N of them instead of prefilling the clips.

The model is randomly initialised with the published Qwen2.5-VL-3B dimensions (nothing is
downloaded), so only timings mean anything. A random model would stop or ramble at random,
so every step decodes exactly --action-tokens tokens, and each context clip's action takes
--clip-tokens action tokens (FAST on chunks of 5 x 7 gives roughly this many). Text goes
through a small byte-level BPE (more tokens per word than Qwen's own, a few dozen in all);
images, 64 tokens each at 224 px, dominate the prompt either way.

    python benchmarks/bench_qwen_gpu.py                 # a GPU: 3B shape, bf16, 224 px
    python benchmarks/bench_qwen_gpu.py --tiny          # CPU: the tiny config (checks the script)

Paper (RTX 4090, 3B): 112 ms/step without context, 165 ms (N=3), 185 ms (N=5).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch


class FixedLengthActionTokenizer:
    """A stand-in for FAST with its vocabulary size: every chunk -> ``length`` ids."""

    def __init__(self, vocab_size: int, length: int) -> None:
        self.vocab_size, self.length = vocab_size, length

    def encode(self, chunk: np.ndarray) -> list[int]:
        flat = np.resize(np.asarray(chunk, dtype=np.float64).ravel(), self.length)
        return [int(v) for v in ((np.clip(flat, -1, 1) + 1) / 2 * (self.vocab_size - 1))]


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="tiny random config (runs on a CPU)")
    p.add_argument("--steps", type=int, default=None, help="timed steps (default 20, tiny 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps (default 3, tiny 1)")
    p.add_argument("--contexts", default="3,5", help="ICWM clip counts, comma-separated")
    p.add_argument("--pool", type=int, default=20, help="probe pool size (resampled from)")
    p.add_argument("--action-tokens", type=int, default=20, help="tokens decoded per step")
    p.add_argument("--clip-tokens", type=int, default=20, help="action tokens per clip")
    p.add_argument("--image-size", type=int, default=None, help="default 224 (tiny: 56)")
    p.add_argument("--dtype", default=None, choices=["bfloat16", "float16", "float32"])
    p.add_argument("--attn", default="sdpa", choices=["sdpa", "eager", "flash_attention_2"])
    p.add_argument("--windows", default="causal,parallel", help="clip layouts to time")
    p.add_argument(
        "--loss-steps", type=int, default=0,
        help="also train each layout this many steps (same seed, same samples: the answer is a "
        "context clip's action) and print the loss; random images, not the tabletop",
    )  # fmt: skip
    args = p.parse_args(argv)
    args.steps = args.steps if args.steps is not None else (3 if args.tiny else 20)
    args.warmup = args.warmup if args.warmup is not None else (1 if args.tiny else 3)
    args.image_size = args.image_size or (56 if args.tiny else 224)
    args.dtype = args.dtype or ("float32" if args.tiny else "bfloat16")
    args.contexts = [int(n) for n in args.contexts.split(",") if n.strip()]
    args.windows = [w.strip() for w in args.windows.split(",") if w.strip()]
    for w in args.windows:
        if w not in ("causal", "parallel"):
            p.error(f"--windows: {w!r} is not one of causal, parallel")
    return args


def build(args: argparse.Namespace, device: torch.device, windows: str = "causal"):
    from transformers import Qwen2_5_VLForConditionalGeneration

    from icwm.models.config import ModelConfig
    from icwm.models.qwen import QwenConfig, assemble_qwen_model
    from icwm.models.qwen.sequence import PatchSpec
    from icwm.models.qwen.tiny import (
        SPECIAL_TOKENS,
        build_tiny_tokenizer,
        qwen25_vl_3b_config,
        tiny_model_config,
    )

    tokenizer = build_tiny_tokenizer()
    if args.tiny:
        config = tiny_model_config(tokenizer)
    else:
        config = qwen25_vl_3b_config()  # its 151,936-row vocabulary; our ids fit inside
        ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
        config.image_token_id = ids["<|image_pad|>"]
        config.video_token_id = ids["<|video_pad|>"]
        config.vision_start_token_id = ids["<|vision_start|>"]
        config.vision_end_token_id = ids["<|vision_end|>"]
    dtype = getattr(torch, args.dtype)
    torch.manual_seed(0)
    with torch.device(device):
        backbone = Qwen2_5_VLForConditionalGeneration._from_config(
            config, dtype=dtype, attn_implementation=args.attn
        )
    qcfg = QwenConfig(
        image_size=args.image_size,
        dtype=args.dtype,
        attn_implementation=args.attn,
        clip_windows=windows,
    )
    model_cfg = ModelConfig(
        variant="icwm", backbone="qwen", obs_mode="rgb", image_size=args.image_size, chunk=5
    )
    action_tokenizer = FixedLengthActionTokenizer(2048, args.clip_tokens)
    model = assemble_qwen_model(
        backbone, tokenizer, PatchSpec(), action_tokenizer, model_cfg, qcfg
    ).eval()
    return model.to(device)


def make_batch(n_clips: int, size: int, rng: np.random.Generator) -> dict:
    def images(*shape):
        return torch.from_numpy(rng.integers(0, 256, (*shape, 3, size, size), dtype=np.uint8))

    return {
        "query_obs": images(1),
        "context_start": images(1, n_clips),
        "context_end": images(1, n_clips),
        "context_actions": torch.from_numpy(rng.uniform(-1, 1, (1, n_clips, 5, 7))).float(),
        "context_mask": torch.ones(1, n_clips, dtype=torch.bool),
        "instruction": ["put the black bowl on the plate"],
        "camera": torch.tensor([[45.0, 35.0]]),
    }


def time_steps(fn, steps: int, warmup: int, sync) -> float:
    """Median ms of ``fn()`` over ``steps`` calls after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> list[dict]:
    args = parse(argv)
    if not args.tiny and not torch.cuda.is_available():
        raise SystemExit(
            "bench_qwen_gpu.py: no CUDA GPU found. It times a randomly initialised model of the "
            "Qwen2.5-VL-3B shape at 224 px, which needs a GPU. Pass --tiny to run the tiny "
            "config on the CPU (checks the script; its figures say nothing about 3B)."
        )
    device = torch.device("cuda" if torch.cuda.is_available() and not args.tiny else "cpu")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    k = args.action_tokens
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(
        f"device {name}; {'tiny' if args.tiny else 'Qwen2.5-VL-3B-shaped'} random model, "
        f"{args.dtype}, {args.image_size} px, {k} tokens decoded per step, "
        f"{args.clip_tokens} action tokens per clip, median of {args.steps} steps"
    )
    if args.loss_steps:
        for windows in args.windows:
            losses = train_losses(build(args, device, windows), args)
            tail = statistics.mean(losses[-5:])
            print(f"loss {windows:8} first {losses[0]:.4f} last {losses[-1]:.4f} "
                  f"mean of last 5 {tail:.4f} ({len(losses)} steps)")  # fmt: skip
    rows = []
    for windows in args.windows:
        model = build(args, device, windows)
        counts = [0, *args.contexts] if windows == args.windows[0] else args.contexts
        rows += time_layout(model, args, counts, windows, sync)
    print_table(rows, args)
    return rows


def train_losses(model, args) -> list[float]:
    """AdamW on ``args.loss_steps`` random ICWM samples (N = the largest context) whose
    answer is in the context (the query image is a clip's start, the target its action):
    the same samples and initial weights for every layout."""
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    rng, losses = np.random.default_rng(5), []
    n = max(args.contexts)
    for _ in range(args.loss_steps):
        batch = make_batch(n, args.image_size, rng)
        j = int(rng.integers(n))  # the query is clip j's start: its action is the answer
        batch["query_obs"] = batch["context_start"][:, j].clone()
        batch["actions"] = batch["context_actions"][:, j].clone()
        loss = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.eval()
    return losses


def time_layout(model, args, counts: list[int], windows: str, sync) -> list[dict]:
    """One row per clip count (0: MV) for a model of one clip layout."""
    rng, k, rows = np.random.default_rng(0), args.action_tokens, []
    for n in counts:
        pool = make_batch(args.pool if n else 0, args.image_size, rng)  # the probe pool
        query = {k_: pool[k_] for k_ in ("query_obs", "instruction", "camera")}
        held_index = torch.arange(n)
        batch = {**query, **{k_: v[:, held_index] for k_, v in pool.items() if k_ not in query}}
        prompt_len = len(model.builder.encode({k_: v[0] for k_, v in batch.items()}, False).ids)
        sync()
        start = time.perf_counter()
        context = model.encode_pool(pool)  # once per deployment
        held = context.select(held_index)
        held.prefixes()  # the held sample's prefix, once per episode
        sync()
        prefix_ms = (time.perf_counter() - start) * 1e3
        draws = np.random.default_rng(1)

        def uncached(batch=batch):
            model.generate(batch, max_new_tokens=k, min_new_tokens=k)

        def held_step(held=held, query=query):
            model.generate(query, context_cache=held, max_new_tokens=k, min_new_tokens=k)

        def resampled(context=context, n=n, query=query, draws=draws):
            index = torch.as_tensor(draws.choice(args.pool, size=n, replace=False))
            chosen = context.select(index) if n else context
            model.generate(query, context_cache=chosen, max_new_tokens=k, min_new_tokens=k)

        rows.append(
            {
                "name": "mv" if n == 0 else f"icwm N={n}" + (" par" if windows != "causal" else ""),
                "windows": windows,
                "prompt_tokens": prompt_len,
                "prefix_ms": prefix_ms,
                "uncached_ms": time_steps(uncached, args.steps, args.warmup, sync),
                "held_ms": time_steps(held_step, args.steps, args.warmup, sync),
                "resampled_ms": time_steps(resampled, args.steps, args.warmup, sync),
            }
        )
    return rows


def print_table(rows: list[dict], args) -> None:
    base = rows[0]["uncached_ms"]
    print(f"{'':12} {'prompt':>7} {'no cache':>10} {'x MV':>6} {'held':>10} {'x MV':>6} "
          f"{'resampled':>10} {'x MV':>6} {'prefix once':>12}")  # fmt: skip
    for r in rows:
        print(
            f"{r['name']:12} {r['prompt_tokens']:7d} {r['uncached_ms']:8.1f}ms "
            f"{r['uncached_ms'] / base:6.2f} {r['held_ms']:8.1f}ms {r['held_ms'] / base:6.2f} "
            f"{r['resampled_ms']:8.1f}ms {r['resampled_ms'] / base:6.2f} {r['prefix_ms']:10.1f}ms"
        )
    print(
        f"held: one sample of N clips per episode (its prefix cached); resampled: N of a "
        f"{args.pool}-clip pool drawn every step (the paper); ratios are against MV without "
        "cache, measured in this run; 'par': parallel clip windows (prefix once = the pool's "
        "clips, each computed once)"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
