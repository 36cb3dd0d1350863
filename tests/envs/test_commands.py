import numpy as np
from PIL import Image

from icwm import cli


def test_render_grid_writes_labelled_png(tmp_path):
    out = tmp_path / "grid.png"
    cli.main(["env", "render", "--azimuths", "45,90", "--image-size", "64", "--out", str(out)])
    img = np.asarray(Image.open(out))
    assert img.shape[1] == 2 * (64 + 8)
    # Held-out tile framed red, training tile framed green.
    assert img[1, 1, 0] > 150 and img[1, 1, 1] < 80
    assert img[1, 72 + 1, 1] > 120 and img[1, 72 + 1, 0] < 80


def test_info_lists_tasks_and_box(capsys):
    cli.main(["env", "info", "--suite", "push"])
    out = capsys.readouterr().out
    assert "push the red block onto the purple zone" in out
    assert "put_red_block_on_plate" not in out and "workspace box" in out
