"""The offscreen renderer's multisample count (``LiberoConfig.multisample``).

On Mesa's software renderer 4x multisampling doubles the cost of a LIBERO frame (the
scene has ~1M mesh vertices), so the CPU presets' 64 px renders go without it."""

from __future__ import annotations


def set_offscreen_samples(sim, samples: int) -> None:
    """Render ``sim`` (robosuite's MjSim) with ``samples`` multisamples. robosuite's render
    context reads the count only when it is created, so it is remade when the count changes."""
    quality = sim.model._model.vis.quality
    if quality.offsamples == samples:
        return
    quality.offsamples = samples
    ctx = sim._render_context_offscreen
    if ctx is not None:
        ctx.gl_ctx.make_current()
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()
