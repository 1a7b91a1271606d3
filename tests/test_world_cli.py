"""``zenav world show``: writes real PNG pictures of a world, fails clearly without a display."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from deploy.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_png(path) -> np.ndarray:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_SIGNATURE
    return matplotlib.image.imread(path)


def test_world_show_writes_a_map(tmp_path, capsys):
    out = tmp_path / "eval2.png"
    assert main(["world", "show", "eval2", "--out", str(out)]) == 0
    img = read_png(out)
    assert img.shape[0] > 300 and img.shape[1] > 300
    assert img[..., :3].std() > 0.05  # not a blank canvas
    assert str(out) in capsys.readouterr().out


def test_world_show_camera_adds_the_frame_and_its_depth(tmp_path):
    plain, with_camera = tmp_path / "map.png", tmp_path / "camera.png"
    assert main(["world", "show", "env2", "--out", str(plain)]) == 0
    assert main(["world", "show", "env2", "--out", str(with_camera), "--camera",
                 "--set", "camera.width=64", "--set", "camera.height=48"]) == 0
    a, b = read_png(plain), read_png(with_camera)
    assert b.shape[1] > 1.5 * a.shape[1]  # three panels side by side


def test_world_show_reports_a_broken_scenario(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[arena]\nsize_m = [4.0, 4.0]\n")
    assert main(["world", "show", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "start" in err
    assert not (tmp_path / "x.png").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="display detection is X11/Wayland")
def test_world_show_gui_without_a_display_is_a_clear_error(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["world", "show", "env1", "--out", str(tmp_path / "x.png"), "--gui"]) == 2
    assert "display" in capsys.readouterr().err


def test_world_show_rooms_draws_random_training_layouts(tmp_path, capsys):
    a, b, c = (tmp_path / f"{n}.png" for n in "abc")
    assert main(["world", "show", "rooms", "--grid", "2", "--seed", "3", "--out", str(a)]) == 0
    assert main(["world", "show", "rooms", "--grid", "2", "--seed", "3", "--out", str(b)]) == 0
    assert main(["world", "show", "rooms", "--grid", "2", "--seed", "4", "--out", str(c)]) == 0
    img_a, img_b, img_c = read_png(a), read_png(b), read_png(c)
    assert img_a.shape[0] > 600  # 2 x 2 maps
    assert np.array_equal(img_a, img_b) and not np.array_equal(img_a, img_c)  # seeded
    assert main(["world", "show", "rooms", "--grid", "9", "--out", str(a)]) == 2
    assert "--grid must be 1..6" in capsys.readouterr().err
