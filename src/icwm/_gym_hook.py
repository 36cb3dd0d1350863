"""Register the ``icwm/*`` Gymnasium ids (``icwm.envs.gym``) without paying for gymnasium.

``import icwm`` calls ``install()``: if gymnasium is already imported the ids are
registered at once; if it is installed but not imported yet, a one-shot import hook
registers them right after ``import gymnasium`` finishes; if it is not installed, nothing
happens. So ``import icwm; import gymnasium; gymnasium.make("icwm/Tabletop-v0")`` and
``gymnasium.make("icwm:icwm/Tabletop-v0")`` both work, and ``import icwm`` (the CLI)
stays as fast as before.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys


def _register() -> None:
    try:
        from icwm.envs.gym import register_envs

        register_envs()
    except Exception as e:  # never break `import gymnasium` for the user
        import warnings

        warnings.warn(f"icwm: could not register its Gymnasium envs ({e})", stacklevel=2)


class _AfterGymnasium(importlib.abc.MetaPathFinder):
    """Finds nothing itself: wraps the real loader of ``gymnasium`` so that registration
    runs once the package has executed, then leaves ``sys.meta_path``."""

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        real_exec = spec.loader.exec_module

        def exec_module(module):
            real_exec(module)
            _register()

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    if "gymnasium" in sys.modules:
        _register()
    elif importlib.util.find_spec("gymnasium") is not None and not any(
        isinstance(f, _AfterGymnasium) for f in sys.meta_path
    ):
        sys.meta_path.insert(0, _AfterGymnasium())
