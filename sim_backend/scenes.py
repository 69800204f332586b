"""Named objects and backgrounds for the simulated bench (FOV pixel units).

Only images: the physics is :mod:`fsitrack.sim.forward`.  Everything is
deterministic (no downloads, no randomness without a seed), so a bench built
from a config is the same bench every time.
"""

from __future__ import annotations

import numpy as np

from .forward import Scene

__all__ = [
    "BACKGROUNDS",
    "OBJECTS",
    "SKIMAGE_IMAGES",
    "SYNTHETIC_OBJECTS",
    "background_image",
    "bundled_image",
    "make_scene",
    "object_image",
]

#: 2-D images shipped inside scikit-image's wheel (``skimage.data.<name>()``, no download).
SKIMAGE_IMAGES = (
    "astronaut", "brick", "camera", "cat", "cell", "checkerboard", "chelsea", "clock", "coffee",
    "coins", "colorwheel", "grass", "gravel", "horse", "hubble_deep_field", "immunohistochemistry",
    "logo", "microaneurysms", "moon", "page", "retina", "rocket", "shepp_logan_phantom", "text",
)
#: Objects the bench draws itself (sharp edges, known centroid) rather than loading.
SYNTHETIC_OBJECTS = ("disk", "square", "letter_f", "star")
OBJECTS = SYNTHETIC_OBJECTS + SKIMAGE_IMAGES
#: Backgrounds drawn by the bench, then any bundled image.
DRAWN_BACKGROUNDS = ("dark", "flat", "gradient", "texture")
BACKGROUNDS = DRAWN_BACKGROUNDS + SKIMAGE_IMAGES


def bundled_image(name: str) -> np.ndarray:
    """A scikit-image bundled image as float grayscale in [0, 1] (nothing is downloaded)."""
    from skimage import color, data

    if name not in SKIMAGE_IMAGES:
        raise ValueError(f"unknown image {name!r} (known: {', '.join(SKIMAGE_IMAGES)})")
    img = np.asarray(getattr(data, name)())
    if img.ndim == 3:
        img = color.rgb2gray(img[..., :3])
    img = img.astype(np.float64)
    top = img.max()
    if top > 1.0:
        img = img / (255.0 if top <= 255.0 else top)
    return np.clip(img, 0.0, 1.0)


def _resized(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    from skimage.transform import resize

    return np.clip(resize(img, shape, anti_aliasing=True), 0.0, 1.0)


def object_image(name: str, size: int, level: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(obj, mask)`` of a ``size x size`` object; ``mask`` is 1 where it is opaque."""
    if size < 2:
        raise ValueError(f"object size must be >= 2 px, got {size}")
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    c = size / 2.0
    if name == "disk":
        mask = ((xx - c) ** 2 + (yy - c) ** 2 <= (0.45 * size) ** 2).astype(float)
        obj = level * mask
    elif name == "square":
        mask = np.ones((size, size))
        obj = np.full((size, size), float(level))
    elif name == "letter_f":  # asymmetric, so a flipped or transposed image shows
        mask = np.zeros((size, size))
        w = max(1, size // 5)
        mask[:, :w] = 1
        mask[:w, :] = 1
        mask[size // 2 - w // 2 : size // 2 - w // 2 + w, : (3 * size) // 4] = 1
        obj = level * mask
    elif name == "star":  # the paper's second experiment: a pentagram cut from white paper
        ang = np.pi / 2 + np.arange(10) * np.pi / 5  # a point up, then every 36 degrees
        rad = np.where(np.arange(10) % 2 == 0, 0.48 * size, 0.48 * size * 0.382)
        vx, vy = c + rad * np.cos(ang), c - rad * np.sin(ang)
        # 4 x 4 supersampled inside-polygon test (even-odd rule): soft, area-true edges
        sub = (np.arange(4) + 0.5) / 4
        px = (np.arange(size)[:, None] + sub[None, :]).ravel()
        X, Y = np.meshgrid(px, px)
        inside = np.zeros(X.shape, dtype=bool)
        for i in range(10):
            x1, y1, x2, y2 = vx[i], vy[i], vx[i - 1], vy[i - 1]
            crosses = (y1 > Y) != (y2 > Y)
            inside ^= crosses & (X < (x2 - x1) * (Y - y1) / np.where(y2 == y1, 1e-12, y2 - y1) + x1)
        mask = inside.reshape(size, 4, size, 4).mean(axis=(1, 3))
        obj = level * mask
    elif name == "camera":  # the cameraman's head and shoulders, as the bench always used
        img = _resized(bundled_image("camera")[40:300, 130:390], (size, size))
        mask = np.ones((size, size))
        obj = level * img
    elif name in SKIMAGE_IMAGES:  # a textured, opaque square cut from a real image
        mask = np.ones((size, size))
        obj = level * _resized(bundled_image(name), (size, size))
    else:
        raise ValueError(f"unknown object {name!r} (known: {', '.join(OBJECTS)})")
    return obj, mask


def background_image(name: str, M: int, N: int, level: float = 0.1) -> np.ndarray:
    """An ``N x M`` background."""
    if name == "dark":
        return np.zeros((N, M))
    if name == "flat":
        return np.full((N, M), float(level))
    yy, xx = np.mgrid[0:N, 0:M]
    if name == "gradient":
        return level * (0.5 + 0.5 * (xx / max(M - 1, 1) + yy / max(N - 1, 1)) / 2.0)
    if name == "texture":
        return level * (1.0 + 0.3 * np.sin(2 * np.pi * xx / 11.0) * np.cos(2 * np.pi * yy / 7.0))
    if name in SKIMAGE_IMAGES:  # a cluttered real background, as in the paper's second experiment
        return level * _resized(bundled_image(name), (N, M))
    raise ValueError(f"unknown background {name!r} (known: {', '.join(BACKGROUNDS)})")


def make_scene(
    M: int,
    N: int,
    *,
    object: str = "disk",  # the config's keys: bench.scene.object, object_size_px, background
    object_size_px: int = 8,
    level: float = 1.0,
    background: str = "gradient",
    background_level: float = 0.1,
) -> Scene:
    obj, mask = object_image(object, object_size_px, level)
    return Scene(obj, mask, background_image(background, M, N, background_level))
