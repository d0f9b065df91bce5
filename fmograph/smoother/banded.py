"""Vectorised normal equations of a chain graph, solved by banded Cholesky (LAPACK).

A track's linearised graph is a chain: every factor touches one state or two consecutive ones,
plus a handful of shared variables (each plane's restitution and friction, the drag).  Its
information matrix is block-tridiagonal with a thin dense border ("arrowhead").  Here the
blocks are summed with ``einsum`` over all factors at once, the tridiagonal part is factorised
as a band matrix (bandwidth 11) by LAPACK, and the border is handled by a Schur complement.
That is the same elimination GTSAM's multifrontal solver performs on a chain (see
``graph.solve_segment(..., linear_solver="gtsam")``, and the test that holds both equal), without
building one Python object per factor.

Marginal covariances (the diagonal blocks of the inverse) come from the block recursion
``Σ_kk = D_k⁻¹ + G_k Σ_{k+1,k+1} G_kᵀ`` — the Rauch–Tung–Striebel smoother in information form.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dpbtrf, dpbtrs

STATE = 6
BANDWIDTH = 2 * STATE - 1  # lower bandwidth of a block-tridiagonal matrix with 6×6 blocks


@dataclass(frozen=True)
class NormalEquations:
    """H δ = g for K chained states (blocks) and E shared variables (border)."""

    diagonal: np.ndarray  # (K, 6, 6)   H_kk
    lower: np.ndarray  # (K−1, 6, 6)   H_{k+1,k}
    border: np.ndarray  # (K, 6, E)     H_{k,extra}
    corner: np.ndarray  # (E, E)        H_{extra,extra}
    gradient: np.ndarray  # (K, 6)
    gradient_extra: np.ndarray  # (E,)


def _is_run(keys: np.ndarray, start: int, length: int) -> bool:
    """Whether ``keys`` is exactly start, start+1, …, start+length−1."""
    return keys.size == length and (length == 0 or (keys[0] == start and keys[-1] == start + length - 1))


def _strictly_increasing(keys: np.ndarray) -> bool:
    return keys.size < 2 or bool(np.all(keys[1:] > keys[:-1]))


def _scatter_add(target: np.ndarray, keys: np.ndarray, values: np.ndarray) -> None:
    """``target[keys] += values`` summing repeated keys; a plain fancy-index add when none repeat."""
    if _strictly_increasing(keys):
        target[keys] += values
    else:
        np.add.at(target, keys, values)


def _gram(A: np.ndarray) -> np.ndarray:
    """AᵀA per row of a batch (n, r, c) → (n, c, c); matmul beats einsum for these sizes."""
    return np.swapaxes(A, 1, 2) @ A


def _transpose_times(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Aᵀb per row: (n, r, c), (n, r) → (n, c)."""
    return (np.swapaxes(A, 1, 2) @ b[:, :, None])[:, :, 0]


def assemble(
    K: int,
    n_extra: int,
    unary: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    pair_extra: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    extra_priors: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    damping: float = 0.0,
) -> NormalEquations:
    """Sum JᵀJ and Jᵀb of whitened factors.

    ``unary``: (keys (M,), A (M, r, 6), b (M, r)) groups on single states.
    ``pairs``: (first state i (N,), A_i (N, r, 6), A_j (N, r, 6), b (N, r)) on states i, i+1.
    ``pair_extra``: (pair rows (n,), extra columns (c,), A_extra (n, r, c)) — the same pair
    factors' columns on shared variables.
    ``extra_priors``: (columns (c,), A (r, c), b (r,)) factors on shared variables only.
    ``damping``: λ added to every diagonal entry (the Levenberg–Marquardt term λ·I).
    """
    diagonal = np.zeros((K, STATE, STATE))
    lower = np.zeros((max(K - 1, 0), STATE, STATE))
    border = np.zeros((K, STATE, n_extra))
    corner = np.zeros((n_extra, n_extra))
    gradient = np.zeros((K, STATE))
    gradient_extra = np.zeros(n_extra)
    for keys, A, b in unary:
        if keys.size == 0:
            continue
        _scatter_add(diagonal, keys, _gram(A))
        _scatter_add(gradient, keys, _transpose_times(A, b))
    first, A_i, A_j, b = pairs
    chain = _is_run(first, 0, K - 1)
    if first.size:
        gram_i, gram_j = _gram(A_i), _gram(A_j)
        cross = np.swapaxes(A_j, 1, 2) @ A_i
        grad_i, grad_j = _transpose_times(A_i, b), _transpose_times(A_j, b)
        if chain:
            # Every interval of the chain once, in order: slices instead of scattered adds.
            diagonal[:-1] += gram_i
            diagonal[1:] += gram_j
            lower += cross
            gradient[:-1] += grad_i
            gradient[1:] += grad_j
        else:
            np.add.at(diagonal, first, gram_i)
            np.add.at(diagonal, first + 1, gram_j)
            np.add.at(lower, first, cross)
            np.add.at(gradient, first, grad_i)
            np.add.at(gradient, first + 1, grad_j)
    for rows, columns, A_e in pair_extra:
        if rows.size == 0:
            continue
        i = first[rows]
        cross_i = np.swapaxes(A_i[rows], 1, 2) @ A_e
        cross_j = np.swapaxes(A_j[rows], 1, 2) @ A_e
        # Only the states these factors touch (a flight piece's lift: that piece's run).
        low, high = int(i.min()), int(i.max()) + 2
        block = np.zeros((high - low, STATE, columns.size))
        _scatter_add(block, i - low, cross_i)
        _scatter_add(block, i + 1 - low, cross_j)
        border[low:high, :, columns] += block
        corner[np.ix_(columns, columns)] += np.einsum("nrc,nrd->cd", A_e, A_e)
        gradient_extra[columns] += np.einsum("nrc,nr->c", A_e, b[rows])
    for columns, A, b_prior in extra_priors:
        corner[np.ix_(columns, columns)] += A.T @ A
        gradient_extra[columns] += A.T @ b_prior
    if damping > 0:
        diagonal[:, np.arange(STATE), np.arange(STATE)] += damping
        corner[np.diag_indices(n_extra)] += damping
    return NormalEquations(diagonal, lower, border, corner, gradient, gradient_extra)


def with_damping(eq: NormalEquations, damping: float) -> NormalEquations:
    """The same equations with λ added to every diagonal entry (states and shared variables)."""
    if damping <= 0:
        return eq
    diagonal = eq.diagonal.copy()
    diagonal[:, np.arange(STATE), np.arange(STATE)] += damping
    corner = eq.corner.copy()
    corner[np.diag_indices(corner.shape[0])] += damping
    return replace(eq, diagonal=diagonal, corner=corner)


@lru_cache(maxsize=64)
def _band_indices(K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat positions in the (BANDWIDTH+1, 6K) band array of the diagonal blocks' lower triangles
    and of the sub-diagonal blocks, with the matching flat positions inside the 6×6 blocks."""
    n = K * STATE
    rows, cols = np.tril_indices(STATE)
    starts = STATE * np.arange(K)
    diagonal_at = ((rows - cols)[None, :] * n + starts[:, None] + cols[None, :]).ravel()
    diagonal_from = (STATE * STATE * np.arange(K)[:, None] + STATE * rows[None, :] + cols[None, :]).ravel()
    r, c = np.meshgrid(np.arange(STATE), np.arange(STATE), indexing="ij")
    r, c = r.ravel(), c.ravel()
    # Block H_{k+1,k}: global row 6(k+1)+r, column 6k+c, offset 6 + r − c ≥ 1.
    lower_at = ((STATE + r - c)[None, :] * n + starts[:-1, None] + c[None, :]).ravel()
    for array in (diagonal_at, diagonal_from, lower_at):
        array.setflags(write=False)
    return diagonal_at, diagonal_from, lower_at


def _band(eq: NormalEquations) -> np.ndarray:
    """LAPACK lower band storage ``ab[i − j, j] = H[i, j]`` of the tridiagonal part."""
    K = eq.diagonal.shape[0]
    ab = np.zeros((BANDWIDTH + 1, K * STATE))
    diagonal_at, diagonal_from, lower_at = _band_indices(K)
    flat = ab.reshape(-1)
    flat[diagonal_at] = eq.diagonal.reshape(-1)[diagonal_from]
    if K > 1:
        flat[lower_at] = eq.lower.reshape(-1)
    return ab


def _band_factor(eq: NormalEquations) -> np.ndarray:
    """Lower band Cholesky factor of the tridiagonal part (LAPACK dpbtrf, no finiteness scan)."""
    factor, info = dpbtrf(_band(eq), lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"{info}-th leading minor not positive definite")
    return factor


def _band_solve(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    solved, info = dpbtrs(factor, rhs, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"illegal value in argument {-info} of dpbtrs")
    return solved


def solve(eq: NormalEquations) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """δ for the states (K, 6) and the shared variables (E,), plus the band factor for reuse."""
    K = eq.diagonal.shape[0]
    factor = _band_factor(eq)
    g = eq.gradient.reshape(-1)
    n_extra = eq.corner.shape[0]
    if n_extra == 0:
        return _band_solve(factor, g).reshape(K, STATE), np.zeros(0), factor
    B = eq.border.reshape(K * STATE, n_extra)
    solved = _band_solve(factor, np.column_stack([g, B]))
    x_g, X = solved[:, 0], solved[:, 1:]
    schur = eq.corner - _border_times(B, X)
    delta_extra = cho_solve(cho_factor(schur), eq.gradient_extra - B.T @ x_g)
    delta = x_g - X @ delta_extra
    return delta.reshape(K, STATE), delta_extra, factor


def _border_times(B: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Bᵀ X for a border B (6K, E) whose columns are non-zero on one run of rows each.

    A flight piece's lift touches only that piece's states, so most of each column is zero;
    the product is summed over each column's non-zero run instead of over all 6K rows.
    """
    nonzero = B != 0.0
    touched = np.flatnonzero(np.any(nonzero, axis=0))
    out = np.zeros((B.shape[1], X.shape[1]))
    if touched.size == 0:
        return out
    first = np.argmax(nonzero[:, touched], axis=0)
    last = B.shape[0] - np.argmax(nonzero[::-1, touched], axis=0)
    if np.all(last - first > 0.5 * B.shape[0]):
        out[touched] = B[:, touched].T @ X  # dense columns (surfaces, the drag): one product
        return out
    for column, start, stop in zip(touched, first, last, strict=True):
        out[column] = B[start:stop, column] @ X[start:stop]
    return out


def marginal_covariances(eq: NormalEquations) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal 6×6 blocks of H⁻¹ for the states, and the shared variables' covariance."""
    K = eq.diagonal.shape[0]
    factor = _band_factor(eq)
    # The band Cholesky factor is the block one: L_kk (lower triangular) and L_{k+1,k}, with the
    # forward-elimination blocks D_k = L_kk L_kkᵀ.  So D_k⁻¹ = L_kk⁻ᵀ L_kk⁻¹ and the smoother
    # gain G_k = D_k⁻¹ H_{k+1,k}ᵀ = L_kk⁻ᵀ L_{k+1,k}ᵀ, all at once instead of K 6×6 inverses.
    diagonal_at, diagonal_from, lower_at = _band_indices(K)
    flat = factor.reshape(-1)
    L_diagonal = np.zeros(K * STATE * STATE)
    L_diagonal[diagonal_from] = flat[diagonal_at]
    L_inv = np.linalg.inv(L_diagonal.reshape(K, STATE, STATE))
    L_inv_t = np.swapaxes(L_inv, 1, 2)
    D_inv = L_inv_t @ L_inv
    # Backward: Σ_KK = D_K⁻¹; Σ_kk = D_k⁻¹ + G_k Σ_{k+1} G_kᵀ (Rauch–Tung–Striebel).
    cov = np.empty((K, STATE, STATE))
    cov[-1] = D_inv[-1]
    if K > 1:
        L_lower = flat[lower_at].reshape(K - 1, STATE, STATE)
        gain = L_inv_t[:-1] @ np.swapaxes(L_lower, 1, 2)
        gain_t = np.swapaxes(gain, 1, 2)
        matmul = np.matmul
        for k in range(K - 2, -1, -1):
            cov[k] = D_inv[k] + matmul(matmul(gain[k], cov[k + 1]), gain_t[k])
    n_extra = eq.corner.shape[0]
    if n_extra == 0:
        return 0.5 * (cov + np.swapaxes(cov, 1, 2)), np.zeros((0, 0))
    # With a border: Σ_states = A⁻¹ + X S⁻¹ Xᵀ, Σ_extra = S⁻¹, X = A⁻¹ B.
    B = eq.border.reshape(K * STATE, n_extra)
    X = _band_solve(factor, B)
    schur_inv = np.linalg.inv(eq.corner - _border_times(B, X))
    Xb = X.reshape(K, STATE, n_extra)
    cov = cov + (Xb @ schur_inv) @ np.swapaxes(Xb, 1, 2)
    return 0.5 * (cov + np.swapaxes(cov, 1, 2)), schur_inv
