"""The 8-node trilinear hexahedron and its 2×2×2 Gauss rule.

Corner order is ANSYS/ArtiSynth's: nodes 0–3 are the bottom face (ζ = −1)
counter-clockwise seen from the top, nodes 4–7 the top face above them.
With this order a right-handed element has a positive Jacobian.
"""
from __future__ import annotations

import numpy as np

#: natural coordinates (ξ, η, ζ) of the eight corners, in corner order
CORNERS = np.array(
    [
        [-1, -1, -1],
        [1, -1, -1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
        [-1, 1, 1],
    ],
    dtype=float,
)

#: the six faces as corner indices, ordered so that the normal points outwards
FACES = np.array(
    [
        [0, 3, 2, 1],  # ζ = −1
        [4, 5, 6, 7],  # ζ = +1
        [0, 1, 5, 4],  # η = −1
        [2, 3, 7, 6],  # η = +1
        [0, 4, 7, 3],  # ξ = −1
        [1, 2, 6, 5],  # ξ = +1
    ],
    dtype=int,
)

#: the twelve edges as corner pairs
EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]],
    dtype=int,
)


def gauss_points() -> tuple[np.ndarray, np.ndarray]:
    """2×2×2 Gauss–Legendre rule on [−1, 1]³: points (8, 3) and weights (8,).

    Exact for polynomials of degree ≤ 3 in each coordinate, hence exact for
    the volume of a trilinear hex (det J is quadratic in each coordinate).
    """
    g = 1.0 / np.sqrt(3.0)
    return CORNERS * g, np.ones(8)


def shape_functions(xi: np.ndarray) -> np.ndarray:
    """N_a(ξ) = ⅛ ∏_k (1 + ξ_k ξ_k^a), for points ``xi`` (p, 3) → (p, 8)."""
    xi = np.atleast_2d(xi)
    return np.prod(1.0 + xi[:, None, :] * CORNERS[None, :, :], axis=2) / 8.0


def shape_gradients(xi: np.ndarray) -> np.ndarray:
    """∂N_a/∂ξ_k at points ``xi`` (p, 3) → (p, 8, 3)."""
    xi = np.atleast_2d(xi)
    f = 1.0 + xi[:, None, :] * CORNERS[None, :, :]  # (p, 8, 3)
    out = np.empty(f.shape)
    for k in range(3):
        others = [j for j in range(3) if j != k]
        out[:, :, k] = CORNERS[None, :, k] * f[:, :, others[0]] * f[:, :, others[1]] / 8.0
    return out
