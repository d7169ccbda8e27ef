"""Decode a written PNG and check what is on it (tests only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

DPI = 110  # mardpg_sim.plots saves every figure at this resolution


def read_png(path: str | Path, figsize_in: tuple[float, float]) -> np.ndarray:
    """The decoded image (H, W, 3) floats in [0, 1]; asserts it is a PNG of the figure's size
    that is not blank (2 % of its pixels drawn: axes and labels alone are about 1 %)."""
    import matplotlib.image as mpimg

    path = Path(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = mpimg.imread(path)[..., :3]
    w, h = figsize_in
    assert img.shape == (round(h * DPI), round(w * DPI), 3), (path, img.shape)
    ink = np.any(img < 0.97, axis=-1).mean()
    assert ink > 0.02, f"{path} is nearly blank ({ink:.1%} of the pixels drawn)"
    return img


def pixels_of(img: np.ndarray, colour: str, tol: float = 0.02) -> int:
    """How many pixels have exactly this matplotlib colour (within ``tol`` per channel)."""
    from matplotlib.colors import to_rgb

    return int(np.all(np.abs(img - np.asarray(to_rgb(colour))) <= tol, axis=-1).sum())


def line_pixels(img: np.ndarray) -> int:
    """Pixels in any of matplotlib's ten cycle colours C0..C9 (the data lines)."""
    return sum(pixels_of(img, f"C{i}") for i in range(10))


def assert_colours(img: np.ndarray, colours: list[str], min_pixels: int = 20) -> None:
    """Every colour is drawn on at least ``min_pixels`` pixels (a line, markers, patches)."""
    counts = {c: pixels_of(img, c) for c in colours}
    missing = {c: n for c, n in counts.items() if n < min_pixels}
    assert not missing, f"colours drawn on fewer than {min_pixels} pixels: {missing}"
