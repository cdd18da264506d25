"""Closed-form 3x3 linear algebra of the belief update: Cholesky factor, SPD solve, Mahalanobis
distance and the Kalman position update.

Element-wise arithmetic on the six entries of a symmetric matrix, which XLA fuses: batched
LAPACK-style factorisations and 3x3 matmuls cost a GEMM call per object on the CPU.
"""

from __future__ import annotations

import chex
import jax.numpy as jnp


def chol3(s: chex.Array) -> chex.Array:
    """Lower Cholesky factor of a symmetric positive definite ``[..., 3, 3]`` matrix, in closed form.

    Element-wise arithmetic that XLA fuses (batched LAPACK-style factorizations are far slower for
    3x3 blocks on GPUs), and backward stable like any Cholesky factorization: an ill-conditioned
    innovation covariance (a long, thin prior plus a small ``R``) keeps its accuracy, which a
    cofactor inverse does not.
    """
    a, b, c = s[..., 0, 0], s[..., 1, 0], s[..., 2, 0]
    d, e, f = s[..., 1, 1], s[..., 2, 1], s[..., 2, 2]
    l00 = jnp.sqrt(a)
    l10, l20 = b / l00, c / l00
    l11 = jnp.sqrt(d - l10 * l10)
    l21 = (e - l20 * l10) / l11
    l22 = jnp.sqrt(f - l20 * l20 - l21 * l21)
    z = jnp.zeros_like(a)
    return jnp.stack([jnp.stack([l00, z, z], -1), jnp.stack([l10, l11, z], -1), jnp.stack([l20, l21, l22], -1)], -2)


def _forward3(l: chex.Array, v: chex.Array) -> chex.Array:
    """Solves ``L x = v`` for lower-triangular ``L [..., 3, 3]`` and ``v [..., 3, K]``."""
    x0 = v[..., 0, :] / l[..., 0, 0, None]
    x1 = (v[..., 1, :] - l[..., 1, 0, None] * x0) / l[..., 1, 1, None]
    x2 = (v[..., 2, :] - l[..., 2, 0, None] * x0 - l[..., 2, 1, None] * x1) / l[..., 2, 2, None]
    return jnp.stack([x0, x1, x2], -2)


def _backward3(l: chex.Array, v: chex.Array) -> chex.Array:
    """Solves ``L^T x = v`` for lower-triangular ``L [..., 3, 3]`` and ``v [..., 3, K]``."""
    x2 = v[..., 2, :] / l[..., 2, 2, None]
    x1 = (v[..., 1, :] - l[..., 2, 1, None] * x2) / l[..., 1, 1, None]
    x0 = (v[..., 0, :] - l[..., 1, 0, None] * x1 - l[..., 2, 0, None] * x2) / l[..., 0, 0, None]
    return jnp.stack([x0, x1, x2], -2)


def spd_solve3(s: chex.Array, v: chex.Array) -> chex.Array:
    """``S^-1 V`` for symmetric positive definite ``S [..., 3, 3]`` and ``V [..., 3, K]`` (Cholesky)."""
    l = chol3(s)
    return _backward3(l, _forward3(l, v))


def mahalanobis_sq(s: chex.Array, innovation: chex.Array) -> chex.Array:
    """``v^T S^-1 v`` for ``S [..., 3, 3]`` SPD and ``v [..., 3]``."""
    w = _forward3(chol3(s), innovation[..., None])[..., 0]
    return jnp.sum(w * w, -1)


def _entries3(a: chex.Array) -> list:
    """The nine entries ``a[..., i, j]`` of a ``[..., 3, 3]`` array as nested lists of arrays."""
    return [[a[..., i, j] for j in range(3)] for i in range(3)]


def _kalman(mean: chex.Array, cov: chex.Array, z: chex.Array, noise) -> tuple[chex.Array, chex.Array]:
    """Kalman update with ``H = I3`` in Joseph form; the result is symmetrised. ``noise``: ``R [3, 3]``.

    Written entry by entry (closed-form Cholesky of ``S = sym(cov) + R``, two triangular solves
    for ``K = cov S^-1``, the Joseph products as sums of three terms) instead of ``@`` on 3x3
    blocks: under ``vmap`` every step is then an element-wise operation on ``[N]`` vectors, which
    XLA fuses into a few loops, where batched 3x3 matrix products become one small GEMM per
    object (the detection update was 5x slower on a CPU that way). Same algorithm and the same
    operations as the matrix form, up to the order of three-term sums.
    """
    c, r = _entries3(cov), _entries3(noise)
    # S = sym(cov) + R; only its lower triangle is read.
    s00, s10, s20, s11, s21, s22 = (0.5 * (c[i][j] + c[j][i]) + r[i][j]
                                    for i, j in ((0, 0), (1, 0), (2, 0), (1, 1), (2, 1), (2, 2)))
    l00 = jnp.sqrt(s00)
    l10, l20 = s10 / l00, s20 / l00
    l11 = jnp.sqrt(s11 - l10 * l10)
    l21 = (s21 - l20 * l10) / l11
    l22 = jnp.sqrt(s22 - l20 * l20 - l21 * l21)
    # X = S^-1 cov column by column (forward then backward substitution); K = X^T.
    k = [[None] * 3 for _ in range(3)]
    for j in range(3):
        y0 = c[0][j] / l00
        y1 = (c[1][j] - l10 * y0) / l11
        y2 = (c[2][j] - l20 * y0 - l21 * y1) / l22
        x2 = y2 / l22
        x1 = (y1 - l21 * x2) / l11
        x0 = (y0 - l10 * x1 - l20 * x2) / l00
        k[j][0], k[j][1], k[j][2] = x0, x1, x2
    a = [[(1.0 - k[i][j]) if i == j else -k[i][j] for j in range(3)] for i in range(3)]
    ac = [[a[i][0] * c[0][j] + a[i][1] * c[1][j] + a[i][2] * c[2][j] for j in range(3)] for i in range(3)]
    kr = [[k[i][0] * r[0][j] + k[i][1] * r[1][j] + k[i][2] * r[2][j] for j in range(3)] for i in range(3)]
    new = [[ac[i][0] * a[j][0] + ac[i][1] * a[j][1] + ac[i][2] * a[j][2]
            + (kr[i][0] * k[j][0] + kr[i][1] * k[j][1] + kr[i][2] * k[j][2]) for j in range(3)] for i in range(3)]
    new_cov = jnp.stack([jnp.stack([0.5 * (new[i][j] + new[j][i]) for j in range(3)], -1) for i in range(3)], -2)
    innov = [z[..., i] - mean[..., i] for i in range(3)]
    new_mean = jnp.stack([mean[..., i] + (k[i][0] * innov[0] + k[i][1] * innov[1] + k[i][2] * innov[2])
                          for i in range(3)], -1)
    return new_mean, new_cov


def kalman_isotropic_entries(mean, cov, z, r):
    """Joseph-form Kalman update with ``H = I3`` and ``R = r I3`` on entries (structure of arrays).

    ``mean``, ``z``: 3 arrays; ``cov``: 3 x 3 nested lists of arrays (``cov[i][j]``); ``r``: the noise
    variance; all of one shape ``[...]``. Returns ``(mean', cov')``: 3 arrays and 3 x 3 nested lists
    whose ``[i][j]`` and ``[j][i]`` are the same array. The Joseph form of ``_kalman``
    (``K = cov S^-1`` with ``S = sym(cov) + r I``, ``(I - K) cov (I - K)^T + K R K^T``) with ``R``'s
    zeros dropped (``K R K^T = r K K^T``), only the six entries on and above the diagonal computed
    (the symmetric result is exact, not averaged), and ``S = L D L^T`` (unit lower ``L``: no square
    roots, 12 divisions instead of ``_kalman``'s 21 and 3 roots; as stable for SPD ``S``). Jitted on
    a CPU, a prior of condition 1e5 against ``R`` gives mean errors of 6e-5 (``_kalman``: 5e-5; both
    ~2e-6 op by op: XLA's rewrites cost the rest); ``tests/test_belief_soa.py`` bounds them.
    """
    c = cov
    s00, s11, s22 = c[0][0] + r, c[1][1] + r, c[2][2] + r
    s10, s20, s21 = 0.5 * (c[1][0] + c[0][1]), 0.5 * (c[2][0] + c[0][2]), 0.5 * (c[2][1] + c[1][2])
    # S = L D L^T (unit lower L, square-root free), then X = S^-1 cov column by column; K = X^T.
    # Divisions, not reciprocal products: XLA keeps each quotient as one fused loop's output
    # instead of recomputing the chain before it in every consumer (measured 3x slower that way).
    # Back substitution as (v_i - sum_m (l_mi d_i) x_m) / d_i with l_mi d_i = s_mi - ..., so every
    # entry of K is a quotient too.
    d0 = s00
    l10, l20 = s10 / d0, s20 / d0
    d1 = s11 - l10 * s10
    e21 = s21 - l20 * s10  # l21 d1
    l21 = e21 / d1
    d2 = s22 - l20 * s20 - l21 * e21
    k = [[None] * 3 for _ in range(3)]
    for j in range(3):
        y1 = c[1][j] - l10 * c[0][j]
        y2 = c[2][j] - l20 * c[0][j] - l21 * y1
        x2 = y2 / d2
        x1 = (y1 - e21 * x2) / d1
        x0 = (c[0][j] - s10 * x1 - s20 * x2) / d0
        k[j][0], k[j][1], k[j][2] = x0, x1, x2
    a = [[(1.0 - k[i][j]) if i == j else -k[i][j] for j in range(3)] for i in range(3)]
    ac = [[a[i][0] * c[0][j] + a[i][1] * c[1][j] + a[i][2] * c[2][j] for j in range(3)] for i in range(3)]
    rk = [[r * k[i][j] for j in range(3)] for i in range(3)]
    upper = {(i, j): (ac[i][0] * a[j][0] + ac[i][1] * a[j][1] + ac[i][2] * a[j][2]
                      + (rk[i][0] * k[j][0] + rk[i][1] * k[j][1] + rk[i][2] * k[j][2]))
             for i in range(3) for j in range(i, 3)}
    new_cov = [[upper[min(i, j), max(i, j)] for j in range(3)] for i in range(3)]
    innov = [z[i] - mean[i] for i in range(3)]
    new_mean = [mean[i] + (k[i][0] * innov[0] + k[i][1] * innov[1] + k[i][2] * innov[2]) for i in range(3)]
    return new_mean, new_cov


def kalman_isotropic(mean: chex.Array, cov: chex.Array, z: chex.Array, r) -> tuple[chex.Array, chex.Array]:
    """``kalman_isotropic_entries`` on arrays: ``mean, z [..., 3]``, ``cov [..., 3, 3]``, ``r [...]``."""
    m, zz = [mean[..., i] for i in range(3)], [z[..., i] for i in range(3)]
    new_mean, new_cov = kalman_isotropic_entries(m, _entries3(cov), zz, r)
    return (jnp.stack(new_mean, -1),
            jnp.stack([jnp.stack(new_cov[i], -1) for i in range(3)], -2))


__all__ = ["chol3", "spd_solve3", "mahalanobis_sq", "kalman_isotropic", "kalman_isotropic_entries"]
