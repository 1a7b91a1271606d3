"""Procedural surface textures, so that worlds look varied without shipping or
downloading image files.

A texture is a grey-level pattern (uint8 RGB, values about 110..255); PyBullet's renderer
multiplies it by the object's colour, so one pattern serves every colour. Patterns are
generated with numpy, written to a temporary TGA file (a format PyBullet's loader reads
and that needs no image library), loaded, and the file is removed again.
"""

from __future__ import annotations

import os
import struct
import tempfile

import numpy as np

TEXTURE_NAMES = ("checker", "stripes", "bricks", "tiles", "wood", "noise", "carpet")


def make_pattern(name: str, size: int = 64, rng: np.random.Generator | None = None) -> np.ndarray:
    """A grey-level pattern (size, size, 3) uint8. With ``rng`` its scale, contrast and
    phase are randomised (domain randomisation); without, it is the canonical look."""
    if name not in TEXTURE_NAMES:
        raise ValueError(f"unknown texture {name!r}; known: {list(TEXTURE_NAMES)}")
    r = rng if rng is not None else np.random.default_rng(TEXTURE_NAMES.index(name))
    jitter = rng is not None
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    period = int(r.integers(6, 24)) if jitter else 16
    if name == "checker":
        g = ((u // period + v // period) % 2).astype(np.float64)
    elif name == "stripes":
        g = ((u // max(period // 2, 1)) % 2).astype(np.float64)
    elif name == "bricks":
        row = v // period
        shift = (row % 2) * period
        mortar = (v % period < 2) | ((u + shift) % (2 * period) < 2)
        g = np.where(mortar, 0.0, 0.8 + 0.2 * r.random((size, size)))
    elif name == "tiles":
        g = np.where((u % period < 1) | (v % period < 1), 0.0, 1.0)
    elif name == "wood":
        freq = r.uniform(0.15, 0.4) if jitter else 0.25
        g = 0.5 + 0.5 * np.sin(freq * (u + 3.0 * np.sin(v / 9.0)) + r.uniform(0, 6.3))
    elif name == "noise":
        coarse = r.random((size // 8 + 1, size // 8 + 1))
        g = np.kron(coarse, np.ones((8, 8)))[:size, :size] * 0.6 + 0.4 * r.random((size, size))
    else:  # carpet: fine uniform speckle
        g = r.random((size, size))
    contrast = r.uniform(0.25, 0.6) if jitter else 0.35
    grey = 255.0 * (1.0 - contrast * (1.0 - g))
    return np.repeat(grey[..., None], 3, axis=2).clip(0, 255).astype(np.uint8)


def write_tga(path: str, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as an uncompressed, top-left-origin TGA file."""
    h, w, _ = rgb.shape
    header = struct.pack("<BBBHHBHHHHBB", 0, 0, 2, 0, 0, 0, 0, 0, w, h, 24, 0x20)
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.ascontiguousarray(rgb[..., ::-1]).tobytes())  # TGA stores BGR


def load_texture(client, rgb: np.ndarray) -> int:
    """Load an (H, W, 3) uint8 image into a PyBullet client; returns the texture id."""
    fd, path = tempfile.mkstemp(suffix=".tga", prefix="zenav-tex-")
    os.close(fd)
    try:
        write_tga(path, rgb)
        tex = client.loadTexture(path)
    finally:
        os.unlink(path)
    if tex < 0:
        raise RuntimeError("PyBullet could not load a generated texture")
    return tex
