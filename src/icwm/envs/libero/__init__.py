"""icwm.envs.libero: LIBERO as a second env backend (optional extra ``.[libero]``).

``make_env("libero", task="libero_object:0", psi=...)`` -> ``LiberoEnv``; importing this
package does not import LIBERO (that happens when an env is built), so it is safe
without the extra. See docs/libero.md.
"""

from icwm.envs.libero.suites import (
    MAX_STEPS,
    canonical_suite,
    get_task,
    import_libero,
    init_states,
    libero_available,
    resolve_tasks,
)


def make_libero(**kwargs):
    from icwm.envs.libero.env import make_libero as _make

    return _make(**kwargs)


__all__ = [
    "MAX_STEPS",
    "canonical_suite",
    "get_task",
    "import_libero",
    "init_states",
    "libero_available",
    "make_libero",
    "resolve_tasks",
]
