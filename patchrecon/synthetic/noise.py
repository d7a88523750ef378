"""Procedural *solid* textures: 3D value noise evaluated at world points, so every view sees the same
texture on a surface. Everything is vectorised numpy and deterministic given the lattice table.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

# Fixed rotations applied per octave so the lattice never lines up with axis-aligned planes.
_ROT = np.array([[0.36, 0.48, -0.80], [-0.80, 0.60, 0.00], [0.48, 0.64, 0.60]])


def lattice_table(seed: int, size: int = 64) -> np.ndarray:
    """(size**3,) float32 random lattice values in [0, 1] (the noise repeats every ``size`` cells)."""
    return np.random.default_rng(seed).random(size**3, dtype=np.float32)


def value_noise(p: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Smooth lattice value noise in [0, 1] at points ``p`` (N, 3) (lattice spacing 1).

    Example:
        >>> table = lattice_table(0)
        >>> n = value_noise(np.random.default_rng(0).normal(size=(1000, 3)) * 10, table)
        >>> bool(n.min() >= 0 and n.max() <= 1)
        True
    """
    return _value_noise_t(np.ascontiguousarray(np.asarray(p, dtype=np.float32).T), table)


def _value_noise_t(pt: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``value_noise`` on transposed float32 points (3, N): contiguous rows are much faster than columns."""
    size = round(len(table) ** (1 / 3))
    mask = size - 1  # size is a power of two
    cell = np.floor(pt)
    f = pt - cell
    s = f * f * (np.float32(3.0) - np.float32(2.0) * f)
    i = cell.astype(np.int64)
    out = np.zeros(pt.shape[1], dtype=np.float32)
    for dx in (0, 1):
        wx = s[0] if dx else 1.0 - s[0]
        ix = ((i[0] + dx) & mask) * size
        for dy in (0, 1):
            wxy = wx * (s[1] if dy else 1.0 - s[1])
            ixy = (ix + ((i[1] + dy) & mask)) * size
            for dz in (0, 1):
                wz = s[2] if dz else 1.0 - s[2]
                out += wxy * wz * table[ixy + ((i[2] + dz) & mask)]
    return out


def fbm(p: np.ndarray, table: np.ndarray, frequency: float, octaves: int = 4) -> np.ndarray:
    """Fractal sum of ``octaves`` value noises (each twice the frequency, half the weight) → [0, 1].

    ``frequency`` is in cycles per scene unit for the first octave.
    """
    q = (np.asarray(p, dtype=np.float64).T * frequency).astype(np.float32)  # (3, N)
    rot = _ROT.astype(np.float32)
    total, norm, weight = np.zeros(q.shape[1], dtype=np.float32), 0.0, 1.0
    for k in range(octaves):
        q = rot @ q
        total += np.float32(weight) * _value_noise_t(q + np.float32(17.0 * k), table)
        norm += weight
        weight *= 0.5
        q = q * np.float32(2.0)
    return (total / np.float32(norm)).astype(np.float64)


def _contrast(n: np.ndarray, gain: float) -> np.ndarray:
    return np.clip(0.5 + (n - 0.5) * gain, 0.0, 1.0)


def pattern_fbm(p: np.ndarray, table: np.ndarray, frequency: float) -> np.ndarray:
    """Cloudy multi-scale noise, contrast-stretched."""
    return _contrast(fbm(p, table, frequency, 4), 3.0)


def pattern_blobs(p: np.ndarray, table: np.ndarray, frequency: float) -> np.ndarray:
    """Sharp-edged blobs (thresholded noise): corner-rich, easy to match."""
    n = fbm(p, table, frequency, 3)
    return 1.0 / (1.0 + np.exp(-(n - 0.5) * 40.0))


def pattern_marble(p: np.ndarray, table: np.ndarray, frequency: float) -> np.ndarray:
    """Stripes bent by turbulence (veins): strong gradients in one direction."""
    turb = fbm(p, table, frequency, 4)
    phase = (0.6 * p[:, 0] + 0.3 * p[:, 1] + 0.74 * p[:, 2]) * frequency * 2.0 * np.pi + 12.0 * turb
    return 0.5 + 0.5 * np.sin(phase)


PATTERNS: dict[str, Callable[[np.ndarray, np.ndarray, float], np.ndarray]] = {
    "fbm": pattern_fbm,
    "blobs": pattern_blobs,
    "marble": pattern_marble,
}
