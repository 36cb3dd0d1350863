"""envs/ is the bottom layer: no module under icwm.envs imports a layer above it."""

import ast
from pathlib import Path

ENVS = Path(__file__).parents[2] / "src" / "icwm" / "envs"
ABOVE = ("data", "tokenizers", "models", "train", "policy", "eval", "analysis", "serve",
         "pipeline", "client")  # fmt: skip


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


def test_envs_import_no_layer_above():
    bad = {
        f"{p.relative_to(ENVS)}: {name}"
        for p in ENVS.rglob("*.py")
        for name in _imports(p)
        if name.split(".")[:2] in [["icwm", layer] for layer in ABOVE]
    }
    assert not bad, sorted(bad)
    assert (ENVS / "tabletop.py").is_file()  # the scan looked at the real package
