"""The ``icwm`` command line.

Every command is a function ``fn(cfg)`` whose single argument is a frozen dataclass; tyro
turns that dataclass into flags (one config mechanism for the whole project). A command's
module may define ``PRESETS: dict[str, Config]``; ``icwm <command> --preset NAME [flags]``
then starts from that preset and the flags override it. Commands are
imported lazily so that ``icwm --help`` is instant and a command only pays for the modules
it uses.
"""

from __future__ import annotations

import importlib
import inspect
import sys
import typing

# "group command" -> ("module:function", one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "quickstart": ("icwm.quickstart:quickstart", "whole cross-view experiment, CPU preset"),
    "run": ("icwm.quickstart:run", "the same pipeline with a named preset (--preset)"),
    "env render": ("icwm.envs.commands:render_grid", "PNG grid of one scene from many views"),
    "env info": ("icwm.envs.commands:info", "tasks, splits and the workspace box"),
    "data collect": ("icwm.data.commands:collect", "record scripted-expert demonstrations"),
    "data render": ("icwm.data.commands:render", "replay demos and render them from many views"),
    "data probe": ("icwm.data.commands:probe", "record random-probing clip pools per view"),
    "data import-hdf5": ("icwm.data.commands:import_hdf5", "read robomimic/LIBERO HDF5 demos"),
    "data export-lerobot": ("icwm.data.lerobot_export:export_lerobot", "-> LeRobot v3 dataset"),
    "data import-lerobot": ("icwm.data.lerobot_import:import_lerobot", "LeRobot v3 -> one view"),
    "data validate": ("icwm.data.commands:validate", "check a dataset, name the first problem"),
    "data info": ("icwm.data.commands:info", "episodes, steps, views, tasks, size"),
    "libero collect": ("icwm.envs.libero.data:collect", "LIBERO scripted-expert demos -> HDF5"),
    "libero replay": ("icwm.envs.libero.data:replay", "replay LIBERO HDF5 demos, render views"),
    "tokenizer fit": ("icwm.tokenizers.commands:fit", "fit a FAST (or binning) tokenizer"),
    "tokenizer stats": ("icwm.tokenizers.commands:stats", "tokens/chunk, error, failures"),
    "train": ("icwm.train.commands:train", "train mv / exp / icwm"),
    "train encoder": ("icwm.models.pretrain:pretrain", "pretrain the RGB encoder on keypoints"),
    "bench latency": ("icwm.models.commands:bench_latency", "ms per inference step"),
    "eval": ("icwm.eval.commands:evaluate", "closed-loop evaluation across viewpoints"),
    "report": ("icwm.eval.commands:report", "tables (Wilson 95% CI) and figures"),
    "analyze": ("icwm.analysis.commands:analyze", "Psi(T) identifiability and other analyses"),
    "serve": ("icwm.serve.commands:serve", "websocket policy server"),
}


def _usage() -> str:
    width = max(len(k) for k in COMMANDS)
    lines = ["usage: icwm <command> [--help] [flags]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def _lookup(argv: list[str]) -> tuple[str, list[str]]:
    for n_words in (2, 1):
        name = " ".join(argv[:n_words])
        if len(argv) >= n_words and name in COMMANDS:
            return name, argv[n_words:]
    groups = sorted({k.split()[0] for k in COMMANDS})
    raise SystemExit(
        f"icwm: unknown command {' '.join(argv[:2])!r}. Valid commands: "
        f"{', '.join(COMMANDS)} (groups: {', '.join(groups)})"
    )


def _pop_preset(args: list[str]) -> tuple[str | None, list[str]]:
    for i, arg in enumerate(args):
        if arg == "--preset":
            if i + 1 >= len(args):
                raise SystemExit("icwm: --preset needs a name")
            return args[i + 1], args[:i] + args[i + 2 :]
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1], args[:i] + args[i + 1 :]
    return None, args


def load_command(name: str):
    """The command's function, its config type and its module's PRESETS (maybe empty)."""
    target, _ = COMMANDS[name]
    module_name, fn_name = target.split(":")
    module = importlib.import_module(module_name)
    fn = getattr(module, fn_name)
    params = list(inspect.signature(fn).parameters.values())
    hints = typing.get_type_hints(fn, include_extras=True)  # keep tyro.conf markers
    if len(params) != 1 or params[0].name not in hints:
        raise TypeError(f"command {name!r}: {target} must take one annotated config argument")
    return fn, hints[params[0].name], getattr(module, "PRESETS", {})


def main(argv: list[str] | None = None) -> None:
    import tyro

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return
    name, rest = _lookup(argv)
    fn, config_type, presets = load_command(name)
    preset, rest = _pop_preset(rest)
    default = None
    if preset is not None:
        if preset not in presets:
            valid = ", ".join(sorted(presets)) or "none (this command has no presets)"
            raise SystemExit(f"icwm {name}: unknown preset {preset!r}. Valid presets: {valid}")
        default = presets[preset]
    # No default=None: for a Union of configs (icwm analyze) tyro warns that None matches none.
    defaults = {} if default is None else {"default": default}
    cfg = tyro.cli(config_type, args=rest, prog=f"icwm {name}", description=fn.__doc__, **defaults)
    fn(cfg)


if __name__ == "__main__":
    main()
