"""Renderer: PNG / GIF files, frame counts and sizes, and frames that depend on the data."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from scarlib.logging.mcap_recorder import McapRecorder
from scarlib.logging.progress import Progress
from scarlib.logging.render import render_gif, render_png, render_recording

N = 9


def _layout(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-3, 3, size=(N, 2)).astype(np.float32)


def _red_pixels(img: np.ndarray) -> int:
    r, g, b = (img[..., c].astype(int) for c in range(3))
    return int(((r > 180) & (g < 90) & (b < 90)).sum())


def test_png_written_and_depends_on_layout(tmp_path: Path) -> None:
    a = iio.imread(render_png(_layout(0), tmp_path / "a.png", delta=0.5, title="a"))
    a2 = iio.imread(render_png(_layout(0), tmp_path / "a2.png", delta=0.5, title="a"))
    b = iio.imread(render_png(_layout(1), tmp_path / "b.png", delta=0.5, title="a"))
    assert a.shape[:2] == (500, 500) and a.shape == b.shape
    np.testing.assert_array_equal(a, a2)  # deterministic
    assert (a != b).any(axis=-1).sum() > 100  # a different layout draws a different picture


def test_png_leader_and_links(tmp_path: Path) -> None:
    pos = _layout(2)
    leader = np.zeros(N, dtype=bool)
    leader[4] = True
    plain = iio.imread(render_png(pos, tmp_path / "p.png"))
    with_leader = iio.imread(render_png(pos, tmp_path / "l.png", leader=leader))
    assert _red_pixels(plain) == 0 and _red_pixels(with_leader) > 20
    idx = np.roll(np.arange(N), 1)[:, None]
    links = iio.imread(render_png(pos, tmp_path / "k.png", neighbours=(idx, np.ones((N, 1), bool))))
    assert (links != plain).any(axis=-1).sum() > 100


def test_gif_frames_and_size(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    T = 6
    positions = np.cumsum(rng.normal(size=(T, N, 2)), axis=0).astype(np.float32)
    leader = np.zeros((T, N), dtype=bool)
    leader[:, 0] = True
    frames = iio.imread(render_gif(positions, tmp_path / "e.gif", delta=0.3, leader=leader, fps=5), index=None)
    assert frames.shape[:3] == (T, 500, 500)
    assert all((frames[t] != frames[t + 1]).any() for t in range(T - 1))  # the agents move
    every2 = iio.imread(render_gif(positions, tmp_path / "e2.gif", leader=leader[0], every=2), index=None)
    assert every2.shape[0] == 3
    with pytest.raises(ValueError):
        render_gif(positions[0], tmp_path / "bad.gif")


def test_render_recording(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    T = 5
    positions = rng.uniform(-2, 2, size=(T, 2, N, 2)).astype(np.float32)
    with McapRecorder(tmp_path / "ep.mcap", {"task": "flocking"}, delta=0.2) as rec:
        for t in range(T):
            rec.add_step(t, positions[t], np.eye(2, N, dtype=bool))
    out = render_recording(tmp_path / "ep.mcap", tmp_path / "renders", env=1)
    assert set(out) == {"gif", "first", "last"} and all(p.exists() for p in out.values())
    assert iio.imread(out["gif"], index=None).shape[0] == T
    first, last = iio.imread(out["first"]), iio.imread(out["last"])
    assert (first != last).any() and _red_pixels(first) > 20


def test_progress_plain_lines(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    with open(log, "w") as stream, Progress(5, desc="train", every_s=3600, stream=stream) as bar:
        for i in range(5):
            bar.update(1, reward=0.123456, it=i)
    lines = log.read_text().splitlines()
    assert lines == ["train 1/5 | reward=0.1235 it=0", "train 5/5 | reward=0.1235 it=4"]
    with open(log, "w") as stream, Progress(5, stream=stream, enabled=False) as bar:
        bar.update(5, reward=1.0)
    assert log.read_text() == ""


def test_progress_tty_uses_tqdm() -> None:
    import io

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    stream = Tty()
    with Progress(3, desc="train", stream=stream) as bar:
        for _ in range(3):
            bar.update(1, reward=2.5)
    out = stream.getvalue()
    assert "train" in out and "3/3" in out and "reward=2.5" in out and "\r" in out
