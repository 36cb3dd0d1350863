"""The ``icwm`` command line.

Every command is a function ``fn(cfg)`` whose single argument is a frozen dataclass; tyro
turns that dataclass into flags (one config mechanism for the whole project). A command's
module may define ``PRESETS: dict[str, Config]``; ``icwm <command> --preset NAME [flags]``
then starts from that preset and the flags override it. Commands are
imported lazily so that ``icwm --help`` is instant and a command only pays for the modules
it uses.

Errors: bad input (``icwm.errors.UserError``, raised by config validation, dataset and
checkpoint checks; a config value tyro rejects; a command's ``SystemExit("message")``)
prints one line ``icwm <command>: error: ...`` to stderr and exits 2. Any other exception
is a bug and keeps its traceback. ``--debug`` (anywhere) or ``ICWM_DEBUG=1`` shows the
traceback of input errors too.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import os
import sys
import typing

from icwm.errors import UserError
from icwm.io import load_attr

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
    "libero collect": ("icwm.data.libero:collect", "LIBERO scripted-expert demos -> HDF5"),
    "libero replay": ("icwm.data.libero:replay", "replay LIBERO HDF5 demos, render views"),
    "tokenizer fit": ("icwm.tokenizers.commands:fit", "fit a FAST (or binning) tokenizer"),
    "tokenizer stats": ("icwm.tokenizers.commands:stats", "tokens/chunk, error, failures"),
    "train": ("icwm.train.commands:train", "train mv / exp / icwm"),
    "train encoder": ("icwm.train.pretrain:pretrain", "pretrain the RGB encoder on keypoints"),
    "train tcp-detector": (
        "icwm.train.tcp_detector:train_detector",
        "the TCP detector clips_geometry reads clips with",
    ),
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
    fn = load_attr(target, f"command {name!r}", wrap=False)
    module = sys.modules[target.partition(":")[0]]
    params = list(inspect.signature(fn).parameters.values())
    hints = typing.get_type_hints(fn, include_extras=True)  # keep tyro.conf markers
    if len(params) != 1 or params[0].name not in hints:
        raise TypeError(f"command {name!r}: {target} must take one annotated config argument")
    return fn, hints[params[0].name], getattr(module, "PRESETS", {})


class UsageExit(SystemExit):
    """Exit status 2 after an input error was printed; ``str()`` is the message."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message

    def __str__(self) -> str:
        return self.message


def _debug_wanted(argv: list[str]) -> tuple[bool, list[str]]:
    env = os.environ.get("ICWM_DEBUG", "").strip().lower() not in ("", "0", "false", "no")
    return env or "--debug" in argv, [a for a in argv if a != "--debug"]


def _flag(argument) -> str:
    flags = getattr(getattr(argument, "lowered", None), "name_or_flags", ())
    return "/".join(flags)


@contextlib.contextmanager
def _config_errors_as_user_errors():
    """A config that tyro cannot build (its ``__post_init__`` raised ValueError, a value
    does not convert, a choice is not valid) becomes a one-line UserError instead of tyro's
    box; other parse errors (unknown or missing flags) keep tyro's box (also status 2)."""
    try:  # tyro's parse-error hook (private in tyro 1.0); without it tyro's box is shown
        from tyro import _errors as te
    except ImportError:
        yield
        return
    if not hasattr(te, "on_parse_error"):
        yield
        return

    def hook(event) -> None:
        if isinstance(event, te.InstantiationFailure):
            flag = _flag(event.argument)
            raise UserError(f"{flag}: {event.message}" if flag else event.message)
        if isinstance(event, getattr(te, "InvalidChoice", ())):
            valid = ", ".join(map(str, event.choices))
            flag = _flag(event.argument)
            raise UserError(f"{flag}: invalid choice {event.value!r}; valid: {valid}")
        if isinstance(event, getattr(te, "BadValue", ())):
            raise UserError(f"{_flag(event.argument)}: {event.reason}")

    with te.on_parse_error(hook):
        yield


def _fail(name: str, message: str) -> UsageExit:
    """Print ``icwm <name>: error: <message>`` on one line; the exception to raise."""
    line = " ".join(str(message).split())
    for head in (f"icwm {name}: ", "icwm: "):  # messages that already say where they are
        line = line.removeprefix(head)
    line = f"icwm {name}: error: {line}" if name else f"icwm: error: {line}"
    print(line, file=sys.stderr)
    return UsageExit(line)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug, argv = _debug_wanted(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return
    name = ""
    try:
        name, rest = _lookup(argv)
        _run(name, rest)
    except UserError as e:
        if debug:
            raise
        raise _fail(name, str(e)) from None
    except SystemExit as e:
        if isinstance(e, UsageExit) or not isinstance(e.code, str):
            raise  # tyro's own parse errors (printed, status 2), --help (0), status codes
        if debug:
            raise
        raise _fail(name, e.code) from None


def _run(name: str, rest: list[str]) -> None:
    import tyro

    from icwm.models.config import rewrite_legacy_flags  # --model.d-model (one release)
    from icwm.registry import rename_flags, resolve

    fn, config_type, presets = load_command(name)
    preset, rest = _pop_preset(rewrite_legacy_flags(rest))
    module = importlib.import_module(COMMANDS[name][0].split(":")[0])
    if preset is None:  # a module may name the preset its commands start from
        preset = getattr(module, "DEFAULT_PRESET", None)
    rest = rename_flags(rest, getattr(module, "RENAMED_FLAGS", {}), f"icwm {name}")
    default = None
    if preset is not None:
        preset = resolve(name, preset, presets)
        if preset not in presets:
            valid = ", ".join(sorted(presets)) or "none (this command has no presets)"
            raise SystemExit(f"icwm {name}: unknown preset {preset!r}. Valid presets: {valid}")
        default = presets[preset]
    # No default=None: for a Union of configs (icwm analyze) tyro warns that None matches none.
    defaults = {} if default is None else {"default": default}
    description = fn.__doc__ or ""
    if presets:  # --preset is read here, before tyro: say which names it takes
        description += f"\n\n--preset NAME starts from a named preset: {', '.join(presets)}"
    with _config_errors_as_user_errors():
        cfg = tyro.cli(
            config_type, args=rest, prog=f"icwm {name}", description=description, **defaults
        )
    fn(cfg)


if __name__ == "__main__":
    main()
