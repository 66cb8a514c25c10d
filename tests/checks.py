"""Checks shared by several test files."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def assert_png(path: str | Path, min_width: int = 200, min_height: int = 150) -> np.ndarray:
    """The file decodes as a PNG of at least the given size in pixels and is not blank (more than one colour,
    and more than a sliver of pixels away from the background). Returns the image array."""
    from matplotlib import image

    path = Path(path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    img = image.imread(path)
    h, w = img.shape[:2]
    assert w >= min_width and h >= min_height, f"{path}: {w} x {h} px, expected at least {min_width} x {min_height}"
    rgb = img[..., :3].reshape(-1, 3)
    background = np.median(rgb, axis=0)
    drawn = np.mean(np.any(np.abs(rgb - background) > 0.05, axis=1))
    assert drawn > 0.005, f"{path} looks blank ({100 * drawn:.2f} % of the pixels differ from the background)"
    return img
