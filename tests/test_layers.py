"""The import layering of docs/architecture.md, checked on the source (every import,
lazy ones inside functions included): a layer imports only the layers below it."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "icwm"
BASE = {"errors", "io", "geometry", "types", "hashing", "registry"}  # stdlib and numpy only
ORDER = ["envs", "data", "tokenizers", "models", "train", "policy", "eval", "analysis", "serve"]
TOP = {"pipeline", "cli", "quickstart", "__main__", "_gym_hook", "__init__"}  # glue: any layer


def allowed(layer: str) -> set[str]:
    """The top-level icwm modules and packages ``layer`` may import."""
    if layer in BASE:
        return BASE
    if layer == "models":  # a model knows tensors and tokens, not simulators or stores
        return BASE | {"tokenizers"}
    if layer == "client":  # robot side: numpy-only modules, no torch, no MuJoCo
        return BASE | {"envs.probe_targets", "serve.protocol"}
    if layer == "pipeline":
        return BASE | set(ORDER)
    if layer in TOP:
        return BASE | set(ORDER) | TOP | {"client"}
    return BASE | set(ORDER[: ORDER.index(layer)])


# Imports that break the rule today, each fixed by another branch of issue 16 (remove the
# line when it merges). Keys: (file relative to src/icwm, imported module).
ALLOWED_FOR_NOW: dict[tuple[str, str], str] = {}


def layer_of(path: Path) -> str:
    rel = path.relative_to(SRC).parts
    return rel[0].removesuffix(".py")


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every ``icwm.*`` import in ``path``; ``from icwm import x`` gives
    ``icwm.x``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "icwm":
                found += [(node.lineno, f"icwm.{a.name}") for a in node.names]
            else:
                found.append((node.lineno, node.module))
    return [(line, m) for line, m in found if m.startswith("icwm.")]


def permits(names: set[str], module: str) -> bool:
    parts = module.split(".")[1:]
    return any(".".join(parts[:n]) in names for n in range(1, len(parts) + 1))


def violations() -> list[str]:
    out = []
    for path in sorted(SRC.rglob("*.py")):
        layer, rel = layer_of(path), str(path.relative_to(SRC))
        for line, module in imports(path):
            target = module.split(".")[1]
            if target == layer or permits(allowed(layer), module):
                continue
            if (rel, module) not in ALLOWED_FOR_NOW:
                out.append(f"{rel}:{line}: {layer} imports {module}")
    return out


def test_no_layer_imports_a_higher_one():
    found = violations()
    assert not found, "import layering broken (docs/architecture.md):\n" + "\n".join(found)


def test_the_allow_list_holds_only_live_exceptions():
    """An entry whose import is gone must be removed, so the list cannot rot."""
    live = {(str(p.relative_to(SRC)), m) for p in SRC.rglob("*.py") for _, m in imports(p)}
    assert not set(ALLOWED_FOR_NOW) - live, sorted(set(ALLOWED_FOR_NOW) - live)


def test_the_checker_sees_a_violation(tmp_path):
    """The walk catches a lazy upward import (a model reaching into the evaluator)."""
    bad = tmp_path / "m.py"
    bad.write_text("def f():\n    from icwm.eval.harness import run_evaluation\n")
    assert imports(bad) == [(2, "icwm.eval.harness")]
    assert not permits(allowed("models"), "icwm.eval.harness")
    assert permits(allowed("client"), "icwm.serve.protocol")
    assert not permits(allowed("client"), "icwm.serve.server")
    assert permits(allowed("policy"), "icwm.train.checkpoint")
