"""Headless PNG figures: UV layouts and projection previews."""

from __future__ import annotations

import numpy as np
import pytest
from _shapes import grid_disk, icosphere
from matplotlib.image import imread

from tissuecarto.plots import plot_projection, plot_uv_layout, projection_preview_image
from tissuecarto.uv import cylindrical_uv, planar_uv


def red_pixels(img: np.ndarray) -> int:
    return int(np.count_nonzero((img[..., 0] > 0.8) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)))


def test_uv_layout_png_written_atomically(tmp_path):
    m = cylindrical_uv(icosphere(3))
    p = plot_uv_layout(m, tmp_path / "layout.png", size=4, dpi=50)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(p)
    assert img.shape[:2] == (200, 200)
    assert [q.name for q in tmp_path.iterdir()] == ["layout.png"]
    assert red_pixels(img) == 0  # a clean map has no flipped triangles to fill


def test_uv_layout_highlights_flipped_triangles(tmp_path):
    disk = planar_uv(grid_disk(8), axis="z")
    uv = disk.uv.copy()
    uv[20] += [0.4, 0.3]  # fold an interior vertex over its neighbours
    img = imread(plot_uv_layout(disk.replace(uv=uv), tmp_path / "f.png", size=3, dpi=60))
    assert red_pixels(img) > 50
    vals = np.arange(disk.n_faces, dtype=float)
    plot_uv_layout(disk, tmp_path / "v.png", face_values=vals, title="values")
    with pytest.raises(ValueError, match="face_values"):
        plot_uv_layout(disk, tmp_path / "w.png", face_values=vals[:-1])
    with pytest.raises(ValueError, match="no UV"):
        plot_uv_layout(grid_disk(3), tmp_path / "n.png")


def test_projection_preview_montage_normalization_and_nan():
    rng = np.random.default_rng(0)
    data = rng.random((2, 3, 16, 20)).astype(np.float32)
    data[1] = data[0] * 1000.0  # per-channel contrast: scale does not matter
    data[:, :, :4] = np.nan
    img = projection_preview_image(data)
    assert img.shape == (2 * 16, 3 * 20) and img.dtype == np.float32
    assert np.all(np.isnan(img[:4])) and np.all(np.isnan(img[16:20]))
    fin = img[np.isfinite(img)]
    assert fin.min() >= 0 and fin.max() <= 1
    np.testing.assert_allclose(img[:16], img[16:], atol=1e-6)
    # channel 0, layer 2 sits in the third column block
    np.testing.assert_array_equal(np.isnan(img[:16, 40:60]), np.isnan(data[0, 2]))
    assert projection_preview_image(np.ones((5, 6))).shape == (5, 6)


class FakeProjection:
    def __init__(self, data, offsets):
        self.data = data
        self.offsets = offsets


def test_plot_projection_from_array_or_object(tmp_path):
    data = np.zeros((1, 3, 32, 32), np.float32)
    data[0, :, 8:24, 8:24] = 1.0
    data[0, :, :4, :] = np.nan
    p = plot_projection(FakeProjection(data, [-2.0, 0.0, 2.0]), tmp_path / "proj.png",
                        dpi=40, max_inches=6)
    img = imread(p)
    assert img.shape[0] > 0 and img.shape[1] > 2 * img.shape[0]  # 3 panels side by side
    assert img.reshape(-1, img.shape[-1])[:, :3].max() > 0.9  # white square drawn
    plot_projection(data[0, 0], tmp_path / "single.png", layers=None, dpi=30)
    plot_projection(data, tmp_path / "sub.png", layers=[1], channels=[0], dpi=30,
                    title="layer 1")
    with pytest.raises(ValueError, match="shape"):
        plot_projection(np.zeros((2, 2, 2, 2, 2)), tmp_path / "bad.png")
    assert sorted(q.name for q in tmp_path.iterdir()) == ["proj.png", "single.png", "sub.png"]
