"""Batched Fréchet derivatives of the matrix exponential (idbench.linalg.expm_frechet_many)
against the block-enlargement identity expm([[A, E], [0, A]]) = [[e^A, L(A, E)], [0, e^A]]
computed by scipy.linalg.expm (an independent algorithm: no Fréchet code involved)."""
import numpy as np
import pytest
from scipy.linalg import expm

from idbench.linalg import expm_frechet_many


def block_oracle(A, E):
    n = A.shape[0]
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = big[n:, n:] = A
    big[:n, n:] = E
    return expm(big)[:n, n:]


@pytest.mark.parametrize("n, scale", [(1, 2.0), (5, 0.01), (12, 0.5), (23, 3.0), (8, 40.0)])
def test_matches_block_enlargement(n, scale):
    """Small norms (no squaring) and large ones (s up to 7 squarings), several directions."""
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n)) * scale
    E = rng.standard_normal((6, n, n))
    got = expm_frechet_many(A, E)
    for e, g in zip(E, got):
        ref = block_oracle(A, e)
        assert np.abs(g - ref).max() <= 1e-12 * max(np.abs(ref).max(), 1.0)


def test_zero_direction_and_linearity():
    """A zero direction gives zero; the derivative is linear in the direction."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal((7, 7))
    E1, E2 = rng.standard_normal((2, 7, 7))
    L = expm_frechet_many(A, np.stack([np.zeros((7, 7)), E1, E2, 2.0 * E1 - 3.0 * E2]))
    assert not np.any(L[0])
    assert np.allclose(L[3], 2.0 * L[1] - 3.0 * L[2], rtol=0, atol=1e-12 * np.abs(L).max())


def test_no_directions():
    assert expm_frechet_many(np.eye(3), np.zeros((0, 3, 3))).shape == (0, 3, 3)
