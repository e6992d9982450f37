"""ERPE Fourier features — the same definition as src/erpe.rs (checked against
tests/data/fourier_vectors.json on both sides).

γ(θ, φ) = [sin(2^k θ)]_k ++ [cos(2^k θ)]_k ++ [sin(2^k φ)]_k ++ [cos(2^k φ)]_k, k = 0..L-1,
with L = FOURIER_OCTAVES = 6, F = 4L = 24 features, computed in float64, stored float32.
"""
import numpy as np

FOURIER_OCTAVES = 6
FOURIER_DIM = 4 * FOURIER_OCTAVES


def fourier_features_np(theta, phi):
    """theta, phi: arrays of the same shape (radians) -> [..., F] float64."""
    theta = np.asarray(theta, dtype=np.float64)[..., None]
    phi = np.asarray(phi, dtype=np.float64)[..., None]
    w = 2.0 ** np.arange(FOURIER_OCTAVES, dtype=np.float64)
    return np.concatenate([np.sin(w * theta), np.cos(w * theta), np.sin(w * phi), np.cos(w * phi)], axis=-1)


def fourier_from_angles(angles):
    """angles: [..., 2] (θ, φ) float -> [..., F] float32 (the erpe_mlp input)."""
    angles = np.asarray(angles)
    return fourier_features_np(angles[..., 0], angles[..., 1]).astype(np.float32)
