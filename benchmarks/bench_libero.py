"""LIBERO backend costs on this machine: render time per frame (128/224/256 px), control
step time and evaluation episodes per hour *before* (agentview + wrist at 256 -> 224,
rendered every step) and *after* (what ``LiberoBackend`` now does: only the camera the
policy reads, at its size, rendered only when the harness reads it: once per replanned
chunk), in one run; optionally the 14-viewpoint PNG grid or a probe-pool GIF.

    python benchmarks/bench_libero.py                  # timings (needs the libero extra)
    python benchmarks/bench_libero.py --grid docs/libero_viewpoints.png

Timings on a shared CPU are noisy (other jobs compete for the cores): the figures are
medians over a few repeats, per process (one core each).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(task: str, repeats: int, steps: int, chunk: int) -> None:
    from icwm.envs.libero.env import DEFAULT_PSI, LiberoConfig, LiberoEnv
    from icwm.envs.psi import CameraConfig
    from icwm.eval.libero_backend import LiberoBackend

    t0 = time.perf_counter()
    env = LiberoEnv(LiberoConfig(task=task, image_size=224, render_size=256))
    print(f"build scene ({task})            {time.perf_counter() - t0:7.2f} s")
    t0 = time.perf_counter()
    env.reset(init_state=0)
    print(f"reset + 10 settle steps          {time.perf_counter() - t0:7.2f} s")
    sim = env._sim
    for size in (128, 224, 256):
        sim.render(width=size, height=size, camera_name="agentview")  # warm the buffers
        dt = _median_time(
            lambda s=size: sim.render(width=s, height=s, camera_name="agentview"), repeats
        )
        print(f"render agentview {size:3d} px          {dt * 1000:7.1f} ms/frame")
    rig = [CameraConfig(azimuth_deg=a) for a in (30, 60, 90, 120, 240, 270, 300, 330)]
    dt = _median_time(lambda: env.render_views(rig), max(1, repeats // 3))
    print(f"render_views, 8 views at 256->224 {dt * 1000 / len(rig):6.1f} ms/view")
    # One scene, two configs (the env reads its cfg on every observation).
    before = env.cfg
    after = LiberoBackend().env_config(task, DEFAULT_PSI, "rgb", 224)
    print(f"before: {_describe(before)} | after: {_describe(after)}")
    per_ep = {}
    for label, cfg, read_every in (("before", before, 1), ("after", after, chunk)):
        env.cfg = cfg
        reset_s = _median_time(lambda: env.reset(init_state=0)[0]["image"], 1)
        step_s = _step_time(env, steps, read_every)
        probe_s = _probe_time(env)
        per_ep[label] = (reset_s, step_s, probe_s)
        print(f"{label:6s} reset {reset_s:5.2f} s, step {step_s * 1000:6.1f} ms "
              f"(obs read every {read_every}), 20 probes {probe_s:5.1f} s")  # fmt: skip
    for n, what in ((135, "expert-length episode (135 steps)"), (280, "failed Object episode")):
        rates = {}
        for probing in (False, True):
            for label, (reset_s, step_s, probe_s) in per_ep.items():
                t = reset_s + n * step_s + (probe_s + reset_s if probing else 0.0)
                rates[label, probing] = 3600 / t
            tag = f"{what}{', + probing' if probing else ''}"
            b, a = rates["before", probing], rates["after", probing]
            print(f"eval {tag:48s} {b:6.1f} -> {a:6.1f} episodes/hour/process "
                  f"({a / b:4.1f}x; policy time excluded)")  # fmt: skip
    env.cfg = dataclasses.replace(before, obs_mode="state")
    env.reset(init_state=0)
    print(f"step, no images (collection)     {_step_time(env, steps, 0) * 1000:7.1f} ms")
    env.close()
    # The CPU presets' 64 px renders: the scene's 4x multisampling against none (the
    # default at render_size <= 128, LiberoConfig.multisample), in one run. After the
    # timings above: closing a scene releases the GL context the others render with.
    small = {}
    for samples in (4, None):
        e = LiberoEnv(LiberoConfig(task=task, image_size=64, render_size=64, multisample=samples))
        e.reset(init_state=0)
        e.render_views(rig[:1])  # warm the buffers
        small[samples] = _median_time(lambda e=e: e.render_views(rig), max(1, repeats // 3))
        e.close()
    print(
        f"render_views, 8 views at 64 px: multisample 4 {small[4] * 1000 / len(rig):6.1f} "
        f"ms/view, off {small[None] * 1000 / len(rig):6.1f} ms/view "
        f"({small[4] / small[None]:.2f}x)"
    )


NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])


def _describe(c) -> str:
    cams = "agentview + wrist" if c.wrist_camera else "agentview only"
    lazy = "rendered when read" if c.lazy_images else "every step"
    return f"{cams}, {c.render_size} -> {c.image_size}, {lazy}"


def _step_time(env, steps: int, read_every: int) -> float:
    """Seconds per control step when the harness reads the observation's image every
    ``read_every`` steps (the replanning cadence; 0: never)."""
    t0 = time.perf_counter()
    for k in range(steps):
        obs = env.step(NOOP)[0]
        if read_every and (k + 1) % read_every == 0 and "image" in obs:
            _ = obs["image"]
    return (time.perf_counter() - t0) / steps


def _probe_time(env, n_probes: int = 20) -> float:
    """Seconds for the evaluation's probing phase (20 random probes of 5 steps)."""
    from icwm.envs.probing import run_probe

    env.reset(init_state=0)
    t0 = time.perf_counter()
    run_probe(env, n_probes=n_probes, strategy="random", rng=np.random.default_rng(0))
    return time.perf_counter() - t0


def grid(task: str, out: str, size: int) -> None:
    from PIL import Image, ImageDraw

    from icwm.envs.libero.env import LiberoConfig, LiberoEnv
    from icwm.envs.psi import AZIMUTH_SPLITS, HELDOUT_AZIMUTHS, CameraConfig

    env = LiberoEnv(LiberoConfig(task=task, image_size=size, render_size=256, obs_mode="state"))
    env.reset(init_state=0)
    azimuths = AZIMUTH_SPLITS["all"]
    views = env.render_views([CameraConfig(azimuth_deg=a) for a in azimuths])
    cols = 7
    rows = (len(azimuths) + cols - 1) // cols
    canvas = Image.new("RGB", (cols * size, rows * (size + 16)), "white")
    draw = ImageDraw.Draw(canvas)
    for i, (az, img) in enumerate(zip(azimuths, views, strict=True)):
        x, y = (i % cols) * size, (i // cols) * (size + 16)
        canvas.paste(Image.fromarray(img), (x, y + 16))
        tag = "held-out" if az in HELDOUT_AZIMUTHS else "train"
        draw.text((x + 4, y + 2), f"az {az:g} ({tag})", fill="black")
    canvas.save(out)
    print(f"wrote {out}: {task} ({env.instruction}), init state 0, {len(azimuths)} azimuths")
    env.close()


def probe_gif(task: str, out: str, size: int, n_probes: int, azimuths=(30.0, 240.0)) -> None:
    """A random-strategy probe pool (as ``icwm.envs.probing`` records it for training and
    evaluation) filmed at every control step from two azimuths side by side."""
    from PIL import Image, ImageDraw

    from icwm.envs.libero.env import LiberoConfig, LiberoEnv
    from icwm.envs.probing import run_probe
    from icwm.envs.psi import CameraConfig

    env = LiberoEnv(LiberoConfig(task=task, image_size=size, render_size=size, obs_mode="state"))
    env.reset(init_state=0)
    cams = [CameraConfig(azimuth_deg=a) for a in azimuths]
    frames: list[Image.Image] = []

    def film(tag: str) -> None:
        views = env.render_views(cams)
        canvas = Image.new("RGB", (len(cams) * size, size + 14), "white")
        draw = ImageDraw.Draw(canvas)
        for i, (az, img) in enumerate(zip(azimuths, views, strict=True)):
            canvas.paste(Image.fromarray(img), (i * size, 14))
            draw.text((i * size + 3, 1), f"az {az:g}  {tag}", fill="black")
        frames.append(canvas)

    step, clip = env.step, [0]

    def filming_step(action):
        result = step(action)
        film(f"probe {clip[0] // 5 + 1}/{n_probes}")
        clip[0] += 1
        return result

    film("home")
    env.step = filming_step
    try:
        run_probe(env, n_probes=n_probes, strategy="random", rng=np.random.default_rng(0))
    finally:
        del env.step
    palette = frames[0].quantize(colors=64)  # one palette, no dithering: a small file
    gif = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    gif[0].save(out, save_all=True, append_images=gif[1:], duration=120, loop=0, optimize=True)
    print(f"wrote {out}: {n_probes} random probes on {task}, {len(frames)} frames")
    env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="libero_spatial:0")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--chunk", type=int, default=5, help="steps between replans (obs reads)")
    p.add_argument("--grid", default="", help="write the 14-viewpoint PNG grid here")
    p.add_argument("--grid-size", type=int, default=160)
    p.add_argument("--probe-gif", default="", help="write a probe pool GIF (two azimuths) here")
    p.add_argument("--probes", type=int, default=8)
    args = p.parse_args()
    if args.grid:
        grid(args.task, args.grid, args.grid_size)
        return
    if args.probe_gif:
        probe_gif(args.task, args.probe_gif, 128, args.probes)
        return
    bench(args.task, args.repeats, args.steps, args.chunk)


if __name__ == "__main__":
    main()
