"""Projection pairs with a known drift field, to test and benchmark the drift measurement.

:func:`sheared_pair` makes two images of one UV map whose pattern slides by a large,
non-uniform field (a shear that grows from a few px to about 50 px along the map, with a cut
and ragged edges, as the caps and the seam of a cylindrical layout), with the true
displacement at every reference pixel. :func:`partly_matching_pair` makes a pair of which only
part matches (as a map lying off the tissue). Used by ``tests/test_drift.py`` and
``benchmarks/bench_drift.py``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["partly_matching_pair", "random_texture", "sheared_pair"]


def random_texture(shape: tuple[int, int], sigma: float = 1.5, channels: int = 2,
                   seed: int = 0) -> np.ndarray:
    """(channels, rows, cols) float64: a periodic Gaussian-blurred random texture, unit std.

    Examples
    --------
    >>> random_texture((32, 48), channels=2).shape
    (2, 32, 48)
    """
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    img = rng.standard_normal((channels, *shape))
    f = ndimage.fourier_gaussian(np.fft.fft2(img, axes=(1, 2)), [0, sigma, sigma])
    img = np.real(np.fft.ifft2(f, axes=(1, 2)))
    return img / img.std()


def sheared_pair(h: int = 256, w: int = 256, top: float = 48.0, seed: int = 5,
                 noise: float = 0.03) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A map pair whose pattern slides by a known, large, non-uniform field.

    The displacement (rows, cols) px is ``(3 sin(2 pi col / w), 2 + (top - 2) (row / (h -
    1))^2)``: along the (periodic) columns from 2 px at the top row to ``top`` px at the
    bottom, up to 11 px of change within one 32-px patch near the bottom at ``top = 48``; the
    moving image is ``moving(x) = reference(x - d(x))`` (cubic spline, periodic). The top and
    bottom 6 rows and a ragged band at the right edge are outside the map (NaN in both).

    Parameters
    ----------
    h, w : int
        Image size, px.
    top : float
        Column shift at the bottom row, px.
    seed : int
    noise : float
        Standard deviation of the noise added to each image (the texture has unit std).

    Returns
    -------
    reference, moving : (2, h, w) float64
        NaN outside the map.
    true : (2, h, w) float64
        The true displacement at each reference pixel: the content at ``y`` is at
        ``x = y + d(x)`` in the moving image (solved by fixed-point iteration).
    mask : (h, w) bool
        The map.

    Examples
    --------
    >>> a, b, true, mask = sheared_pair(64, 64, top=10.0)
    >>> a.shape, bool(np.isnan(a[:, ~mask]).all()), round(float(true[1, 60, 10]), 1)
    ((2, 64, 64), True, 9.9)
    """
    from scipy import ndimage

    rows, cols = np.mgrid[:h, :w].astype(np.float64)

    def field(r, c):
        return 3.0 * np.sin(2 * np.pi * c / w), 2.0 + (top - 2.0) * (r / (h - 1)) ** 2

    img = random_texture((h, w), seed=seed)
    dr, dc = field(rows, cols)
    mov = np.stack([ndimage.map_coordinates(img[k], [rows - dr, cols - dc], order=3,
                                            mode="grid-wrap") for k in range(len(img))])
    xr, xc = rows.copy(), cols.copy()
    for _ in range(30):  # the field's slope is below 0.4 px/px: a contraction
        fr, fc = field(xr, xc)
        xr, xc = rows + fr, cols + fc
    true = np.stack(field(xr, xc))
    rng = np.random.default_rng(seed)
    ragged = w - 6 - (3 * np.sin(rows[:, 0] / 7.0) + 3).astype(int)
    mask = (rows >= 6) & (rows < h - 6) & (cols < ragged[:, None])
    a = np.where(mask, img + noise * rng.standard_normal(img.shape), np.nan)
    b = np.where(mask, mov + noise * rng.standard_normal(img.shape), np.nan)
    return a, b, true, mask


def partly_matching_pair(h: int = 160, w: int = 160, share: float = 0.3, shift: float = 2.0,
                         seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A reference and a moving image (2, h, w) of which only the left ``share`` of the
    columns shows the reference's pattern (moved by ``shift`` px along the columns); the
    rest is an unrelated texture, as a map that lies off the tissue.

    Examples
    --------
    >>> a, b = partly_matching_pair(32, 32)
    >>> a.shape == b.shape == (2, 32, 32)
    True
    """
    a = random_texture((h, w), sigma=2.0, seed=seed)
    other = random_texture((h, w), sigma=2.0, seed=seed + 100)
    f = np.fft.fft2(a, axes=(1, 2))
    k = np.fft.fftfreq(w)[None, None, :]
    b = np.real(np.fft.ifft2(f * np.exp(-2j * np.pi * k * shift), axes=(1, 2)))
    cut = int(share * w)
    b[:, :, cut:] = other[:, :, cut:]
    return a, b
