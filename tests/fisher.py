"""Exact Fisher information of the paper's scalar design (docs/methods.md §5), written
independently:
z_k = h x_k + v_k, k = 1..30 (z_0 missing), x_{k+1} = a x_k + u_k + w_k, x_0 = 0 known,
so z ~ N(μ(θ), Σ(θ)) jointly and F_ij = μ_iᵀΣ⁻¹μ_j + ½tr(Σ⁻¹Σ_iΣ⁻¹Σ_j)."""
import numpy as np


def _moments(a, h, q, r, N=31):
    u = np.zeros(N)
    u[:10], u[10:20] = 1.0, -1.0
    A = np.array([[a ** (k - 1 - j) if j < k else 0.0 for j in range(N)] for k in range(N)])
    mean_x, cov_x = A @ u, q * A @ A.T
    idx = np.arange(1, N)
    return h * mean_x[idx], h * h * cov_x[np.ix_(idx, idx)] + r * np.eye(N - 1)


def scalar_crb(a, h, q, r=0.1, step=1e-6):
    """sqrt(diag(F⁻¹)) at (a, h) with the assumed q, r."""
    _, S = _moments(a, h, q, r)
    Si = np.linalg.inv(S)
    d = []
    for i in range(2):
        up, dn = np.array([a, h]), np.array([a, h])
        up[i] += step
        dn[i] -= step
        (m1, S1), (m2, S2) = _moments(*up, q, r), _moments(*dn, q, r)
        d.append(((m1 - m2) / (2 * step), (S1 - S2) / (2 * step)))
    F = np.array([[d[i][0] @ Si @ d[j][0] + 0.5 * np.trace(Si @ d[i][1] @ Si @ d[j][1])
                   for j in range(2)] for i in range(2)])
    return np.sqrt(np.diag(np.linalg.inv(F)))
