"""Brute-force references written independently of the code under test.

dense_map: the whole MAP problem of docs/methods.md §2 (over x_0 and w_0..w_{N-2}) as one
least-squares
problem; dense_loglik: the joint Gaussian of all present measurements (Cholesky).
"""
import numpy as np


def propagation(system, u, N):
    """x_k = T_k v + c_k with v = [x_0; w_0; ...; w_{N-2}] stacked."""
    Phi, Gu, Gw = system.Phi, system.Gamma_u, system.Gamma_w
    n, q = Phi.shape[0], Gw.shape[1]
    nv = n + q * (N - 1)
    T = np.zeros((N, n, nv))
    c = np.zeros((N, n))
    T[0][:, :n] = np.eye(n)
    for k in range(N - 1):
        T[k + 1] = Phi @ T[k]
        T[k + 1][:, n + q * k:n + q * (k + 1)] += Gw
        c[k + 1] = Phi @ c[k] + Gu @ u[k]
    return T, c


def _whiten(M):
    return np.linalg.cholesky(np.linalg.inv(M)).T


def dense_map(system, u, z, x0bar, P0=None, x0_known=False):
    """Minimize J of docs/methods.md §2 by one lstsq. z may hold NaN (missing).
    Returns (x, w, J)."""
    N = z.shape[0]
    n, q = system.Phi.shape[0], system.Gamma_w.shape[1]
    T, c = propagation(system, u, N)
    nv = n + q * (N - 1)
    rows, rhs = [], []
    if x0_known:  # x_0 = x̄_0 is no unknown: move it into the offsets, keep its columns zero
        c = c + T[:, :, :n] @ x0bar
        T = T.copy()
        T[:, :, :n] = 0.0
        rows.append(np.hstack([np.eye(n), np.zeros((n, nv - n))]))
        rhs.append(np.zeros(n))
    elif P0 is not None:
        Li = _whiten(P0)
        rows.append(np.hstack([Li, np.zeros((n, nv - n))]))
        rhs.append(Li @ x0bar)
    if q:
        Qi = _whiten(system.Q)
        for k in range(N - 1):
            A = np.zeros((q, nv))
            A[:, n + q * k:n + q * (k + 1)] = Qi
            rows.append(A)
            rhs.append(np.zeros(q))
    for k in range(N):
        s = np.isfinite(z[k])
        if not s.any():
            continue
        Ri = _whiten(system.R[np.ix_(s, s)])
        rows.append(Ri @ system.H[s] @ T[k])
        rhs.append(Ri @ (z[k][s] - system.H[s] @ c[k] - system.D[s] @ u[k]))
    A, b = np.vstack(rows), np.concatenate(rhs)
    v = np.linalg.lstsq(A, b, rcond=None)[0]
    res = A @ v - b
    J = 0.5 * float(res @ res)
    x = np.einsum("kij,j->ki", T, v) + c
    return x, v[n:].reshape(N - 1, q), J


def dense_loglik(system, u, z, x0bar, P0):
    """½(eᵀΣ⁻¹e + ln|Σ|) of all present measurements, z ~ N(μ, Σ) jointly."""
    N = z.shape[0]
    n, q = system.Phi.shape[0], system.Gamma_w.shape[1]
    T, c = propagation(system, u, N)
    cov_v = np.zeros((n + q * (N - 1),) * 2)
    cov_v[:n, :n] = P0
    for k in range(N - 1):
        cov_v[n + q * k:n + q * (k + 1), n + q * k:n + q * (k + 1)] = system.Q
    mean_v = np.concatenate([x0bar, np.zeros(q * (N - 1))])
    rows, mus, idx = [], [], []
    for k in range(N):
        for i in range(z.shape[1]):
            if np.isfinite(z[k, i]):
                rows.append(system.H[i] @ T[k])
                mus.append(system.H[i] @ c[k] + system.D[i] @ u[k])
                idx.append((k, i))
    A = np.array(rows)
    mu = A @ mean_v + np.array(mus)
    Rbig = np.zeros((len(idx), len(idx)))
    for a, (k, i) in enumerate(idx):
        for b, (l, j) in enumerate(idx):
            if k == l:
                Rbig[a, b] = system.R[i, j]
    Sigma = A @ cov_v @ A.T + Rbig
    e = np.array([z[k, i] for k, i in idx]) - mu
    L = np.linalg.cholesky(Sigma)
    w = np.linalg.solve(L, e)
    return 0.5 * float(w @ w) + float(np.sum(np.log(np.diag(L))))


def random_system(rng, n=3, m=2, q=2, nu=2):
    """A random stable MIMO system with correlated noise covariances."""
    from idbench.model import System
    Phi = rng.normal(size=(n, n))
    Phi *= 0.9 / max(abs(np.linalg.eigvals(Phi)))
    A = rng.normal(size=(q, q))
    B = rng.normal(size=(m, m))
    return System(Phi, rng.normal(size=(n, nu)), rng.normal(size=(n, q)),
                  rng.normal(size=(m, n)), rng.normal(size=(m, nu)),
                  A @ A.T + 0.3 * np.eye(q), B @ B.T + 0.2 * np.eye(m))
