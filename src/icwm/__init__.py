"""icwm: In-Context World Modeling for robot policies.

A policy reads a few interaction clips ``(o_start, action, o_end)`` recorded under the
current system configuration psi (camera viewpoint, morphology), identifies psi in
context, and acts: ``pi(a_t | Psi(T), o_t, l)``.
"""

import os

# MuJoCo picks its GL backend at import time; headless EGL (Mesa on a CPU) is the default
# here so that nothing needs a display. Users can still export MUJOCO_GL=osmesa or glfw.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

# gymnasium.make("icwm/Tabletop-v0"): registered once gymnasium is imported (icwm.envs.gym).
from icwm import _gym_hook  # noqa: E402

_gym_hook.install()
