"""icwm.io: the one atomic-write helper, figure save and ``module:attr`` loader."""

import json

import pytest

from icwm.errors import UserError
from icwm.io import atomic_path, load_attr, save_figure, write_json_atomic, write_text_atomic


def test_atomic_path_replaces_on_success_and_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    write_text_atomic(target, "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("writer died")
    assert target.read_text() == "old"  # a failed write keeps the previous file
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]
    path = write_json_atomic(target, {"b": 1, "a": [2]})
    assert path == target and json.loads(target.read_text()) == {"a": [2], "b": 1}
    assert target.read_text().index('"a"') < target.read_text().index('"b"')  # sorted keys


def test_store_prefix_names_the_writer_pid(tmp_path):
    import os

    from icwm.io import temp_beside

    name = temp_beside(tmp_path / "meta.json", ".tmp-").name
    assert name.startswith(".tmp-meta.json.") and name.split(".")[-2] == str(os.getpid())


def test_save_figure_writes_a_png(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "f.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)


def test_load_attr_names_the_problem():
    assert load_attr("json:dumps") is json.dumps
    with pytest.raises(UserError, match="backend must look like 'module:attr'"):
        load_attr("json.dumps", "backend")
    with pytest.raises(UserError, match="'json:nope' cannot be loaded"):
        load_attr("json:nope")
    with pytest.raises(UserError, match="No module named"):
        load_attr("no_such_module_xyz:f")
    with pytest.raises(AttributeError):  # the package's own registries keep the traceback
        load_attr("json:nope", wrap=False)
