"""Rank-K Hankel DMD matrices of many short runs in C: the fast path of the training reward.

Private to :mod:`koopman_place.dmd`. Per run the torch path
(:func:`koopman_place.dmd._hankel_dmd_eigvals_unsorted`) costs a copy of the
Hankel matrix, a batched product and a batched LAPACK ``syevd``; at the
engine's sizes (600 runs of 200 samples, ``D tau`` = 10 or 15) the ``syevd``
calls alone are more than half of it. Here one C call does every run:

1. the run is scaled to a unit maximum (as the torch path does);
2. the Gram matrix ``H H^T`` of the Hankel matrix is formed from the
   ``tau + 1`` lagged products of the run, minus the few samples outside
   each block, instead of from the Hankel matrix itself;
3. ``H1 H1^T`` is reduced to tridiagonal form by Householder reflections and
   diagonalised by the implicit QL method (Wilkinson's ``tred2``/``tql2``),
   at fixed sizes the compiler unrolls;
4. ``Ahat = U^T (H2 H1^T) U S^-2`` from the ``K`` leading eigenpairs, with
   the torch path's guard for unresolved singular values.

The eigenvalues of ``Ahat`` (a ``K x K`` matrix) are then taken in torch.
The algorithm is the torch path's; the arithmetic differs, so the
eigenvalues agree with it to rounding (1e-12 on the tests), not to the last
bit. A run whose QL iteration does not converge comes back as NaN and is
redone on the torch path by the caller.
"""

import ctypes

import numpy as np

from ._compiled import as_void_p, build_library

# Largest D * delay the kernel is built for: its matrices live on the C stack.
MAX_ROWS = 32

_SOURCE = r"""
#include <math.h>
#include <string.h>
#define D KP_D
#define DELAY KP_DELAY
#define K KP_K
#define NR (D * DELAY)
#define NF (D * (DELAY + 1))

/* sqrt(a^2 + b^2) without the cost of hypot(); rescaled where a square would over- or underflow. */
static inline double kp_pyth(double a, double b) {
  double fa = fabs(a), fb = fabs(b), m = fa > fb ? fa : fb;
  if (m > 1e150 || (m < 1e-150 && m > 0.0)) {
    double x = fa / m, y = fb / m;
    return m * sqrt(x * x + y * y);
  }
  return sqrt(fa * fa + fb * fb);
}

/* Householder reduction of the symmetric a (lower triangle read) to tridiagonal form: d the
   diagonal, e the subdiagonal in e[1..n); a is overwritten by the orthogonal transform. */
static void kp_tred2(double a[NR][NR], double *d, double *e) {
  for (int i = NR - 1; i > 0; --i) {
    int l = i - 1;
    double h = 0.0, scale = 0.0;
    if (l > 0) {
      for (int k = 0; k <= l; ++k) scale += fabs(a[i][k]);
      if (scale == 0.0) {
        e[i] = a[i][l];
      } else {
        for (int k = 0; k <= l; ++k) { a[i][k] /= scale; h += a[i][k] * a[i][k]; }
        double f = a[i][l];
        double g = f >= 0.0 ? -sqrt(h) : sqrt(h);
        e[i] = scale * g;
        h -= f * g;
        a[i][l] = f - g;
        f = 0.0;
        for (int j = 0; j <= l; ++j) {
          a[j][i] = a[i][j] / h;
          g = 0.0;
          for (int k = 0; k <= j; ++k) g += a[j][k] * a[i][k];
          for (int k = j + 1; k <= l; ++k) g += a[k][j] * a[i][k];
          e[j] = g / h;
          f += e[j] * a[i][j];
        }
        double hh = f / (h + h);
        for (int j = 0; j <= l; ++j) {
          f = a[i][j];
          e[j] = g = e[j] - hh * f;
          for (int k = 0; k <= j; ++k) a[j][k] -= (f * e[k] + g * a[i][k]);
        }
      }
    } else {
      e[i] = a[i][l];
    }
    d[i] = h;
  }
  d[0] = 0.0;
  e[0] = 0.0;
  for (int i = 0; i < NR; ++i) {
    int l = i - 1;
    if (d[i] != 0.0) {
      for (int j = 0; j <= l; ++j) {
        double g = 0.0;
        for (int k = 0; k <= l; ++k) g += a[i][k] * a[k][j];
        for (int k = 0; k <= l; ++k) a[k][j] -= g * a[k][i];
      }
    }
    d[i] = a[i][i];
    a[i][i] = 1.0;
    for (int j = 0; j <= l; ++j) a[j][i] = a[i][j] = 0.0;
  }
}

/* Implicit QL with Wilkinson shifts on the tridiagonal (d, e); z[i] (a row, so that a rotation
   touches two contiguous rows) starts as the i-th column of the transform and ends as the
   eigenvector of d[i]. Returns 1 when an eigenvalue needs more than 60 iterations. */
static int kp_tql2(double *d, double *e, double z[NR][NR]) {
  for (int i = 1; i < NR; ++i) e[i - 1] = e[i];
  e[NR - 1] = 0.0;
  for (int l = 0; l < NR; ++l) {
    int iter = 0, m;
    do {
      for (m = l; m < NR - 1; ++m) {
        double dd = fabs(d[m]) + fabs(d[m + 1]);
        if (fabs(e[m]) <= 2.220446049250313e-16 * dd) break;
      }
      if (m != l) {
        if (iter++ == 60) return 1;
        double g = (d[l + 1] - d[l]) / (2.0 * e[l]);
        double r = kp_pyth(g, 1.0);
        g = d[m] - d[l] + e[l] / (g + (g >= 0.0 ? fabs(r) : -fabs(r)));
        double s = 1.0, c = 1.0, p = 0.0;
        int i;
        for (i = m - 1; i >= l; --i) {
          double f = s * e[i], b = c * e[i];
          e[i + 1] = (r = kp_pyth(f, g));
          if (r == 0.0) { d[i + 1] -= p; e[m] = 0.0; break; }
          s = f / r;
          c = g / r;
          g = d[i + 1] - p;
          r = (d[i] - g) * s + 2.0 * c * b;
          d[i + 1] = g + (p = s * r);
          g = c * r - b;
          double *z0 = z[i], *z1 = z[i + 1];
          for (int k = 0; k < NR; ++k) {
            double t1 = z1[k], t0 = z0[k];
            z1[k] = s * t0 + c * t1;
            z0[k] = c * t0 - s * t1;
          }
        }
        if (r == 0.0 && i >= l) continue;
        d[l] -= p;
        e[l] = g;
        e[m] = 0.0;
      }
    } while (m != l);
  }
  return 0;
}

/* Ahat (N, K, K) of the runs Y (N, T, D); y is scratch of T * D doubles. Returns the number of
   runs whose QL iteration failed (their Ahat is NaN). */
long long kp_dmd_ahat(const double *Y, long long N, long long T, double tiny, double eps,
                      double *y, double *Ahat) {
  const long long ncols = T - DELAY;
  long long bad = 0;
  for (long long r = 0; r < N; ++r) {
    const double *yr = Y + r * T * D;
    double *out = Ahat + r * K * K;
    double mx = 0.0;
    for (long long i = 0; i < T * D; ++i) { double v = fabs(yr[i]); mx = v > mx ? v : mx; }
    if (mx < tiny) mx = tiny;
    for (long long i = 0; i < T * D; ++i) y[i] = yr[i] / mx;
    /* R[lag][a][b] = sum_s y[s][a] y[s + lag][b] over the whole run, in four partial sums. */
    double R[DELAY + 1][D][D];
    for (int lag = 0; lag <= DELAY; ++lag) {
      double acc[4][D][D];
      memset(acc, 0, sizeof acc);
      long long n = T - lag, s = 0;
      for (; s + 4 <= n; s += 4)
        for (int q = 0; q < 4; ++q) {
          const double *u = y + (s + q) * D, *v = y + (s + q + lag) * D;
          for (int a = 0; a < D; ++a)
            for (int b = 0; b < D; ++b) acc[q][a][b] += u[a] * v[b];
        }
      for (; s < n; ++s) {
        const double *u = y + s * D, *v = y + (s + lag) * D;
        for (int a = 0; a < D; ++a)
          for (int b = 0; b < D; ++b) acc[0][a][b] += u[a] * v[b];
      }
      for (int a = 0; a < D; ++a)
        for (int b = 0; b < D; ++b)
          R[lag][a][b] = (acc[0][a][b] + acc[1][a][b]) + (acc[2][a][b] + acc[3][a][b]);
    }
    /* G[iD + a][jD + b] = sum_{t < ncols} y[t + i][a] y[t + j][b]: the Gram matrix H H^T, each
       block its lag's sum minus the samples before t = 0 and after t = ncols - 1. */
    double G[NF][NF];
    for (int i = 0; i <= DELAY; ++i)
      for (int j = i; j <= DELAY; ++j) {
        int lag = j - i;
        for (int a = 0; a < D; ++a)
          for (int b = 0; b < D; ++b) {
            double v = R[lag][a][b];
            for (int s = 0; s < i; ++s) v -= y[s * D + a] * y[(s + lag) * D + b];
            for (long long s = i + ncols; s + lag < T; ++s) v -= y[s * D + a] * y[(s + lag) * D + b];
            G[i * D + a][j * D + b] = v;
            G[j * D + b][i * D + a] = v;
          }
      }
    double A[NR][NR], Z[NR][NR], dg[NR], e[NR];
    for (int i = 0; i < NR; ++i)
      for (int j = 0; j < NR; ++j) A[i][j] = G[i][j];
    kp_tred2(A, dg, e);
    for (int i = 0; i < NR; ++i)
      for (int k = 0; k < NR; ++k) Z[i][k] = A[k][i];
    if (kp_tql2(dg, e, Z)) {
      for (int k = 0; k < K * K; ++k) out[k] = NAN;
      ++bad;
      continue;
    }
    /* The K largest eigenvalues (s^2), largest first, and the torch path's guard. */
    int top[K];
    char used[NR];
    memset(used, 0, sizeof used);
    for (int k = 0; k < K; ++k) {
      int best = -1;
      for (int i = 0; i < NR; ++i)
        if (!used[i] && (best < 0 || dg[i] > dg[best])) best = i;
      used[best] = 1;
      top[k] = best;
    }
    double thr = (NR > ncols ? NR : ncols) * eps * dg[top[0]], sinv[K];
    for (int k = 0; k < K; ++k) sinv[k] = dg[top[k]] <= thr ? 0.0 : 1.0 / dg[top[k]];
    /* Ahat = U^T (H2 H1^T) U S^-2, where H2 H1^T = G[D:, :NR]. */
    double CU[NR][K];
    for (int i = 0; i < NR; ++i)
      for (int k = 0; k < K; ++k) {
        double acc = 0.0;
        const double *u = Z[top[k]];
        for (int j = 0; j < NR; ++j) acc += G[D + i][j] * u[j];
        CU[i][k] = acc;
      }
    for (int k = 0; k < K; ++k)
      for (int l = 0; l < K; ++l) {
        double acc = 0.0;
        const double *u = Z[top[k]];
        for (int i = 0; i < NR; ++i) acc += u[i] * CU[i][l];
        out[k * K + l] = acc * sinv[l];
      }
  }
  return bad;
}
"""

_LIBS = {}


def _library(D, delay, K):
    """The kernel compiled for ``(D, delay, K)`` (cached), or None without a compiler."""
    key = (int(D), int(delay), int(K))
    if key not in _LIBS:
        defines = "".join(f"#define KP_{name} {value}\n"
                          for name, value in (("D", key[0]), ("DELAY", key[1]), ("K", key[2])))
        lib = build_library([], defines + _SOURCE)
        if lib is not None:
            lib.kp_dmd_ahat.restype = ctypes.c_longlong
            p, ll, dbl = ctypes.c_void_p, ctypes.c_longlong, ctypes.c_double
            lib.kp_dmd_ahat.argtypes = [p, ll, ll, dbl, dbl, p, p]
        _LIBS[key] = lib
    return _LIBS[key]


def supported(D, delay, K):
    """Whether the kernel serves runs of `D` outputs at this `delay` and rank `K`."""
    return D * delay <= MAX_ROWS and 1 <= K <= D * delay


def dmd_ahat(Y, delay, K, tiny, eps):
    """``Ahat (N, K, K)`` of the finite runs ``Y (N, T, D)`` and a mask of runs to redo, or None.

    None when no compiler is available. `tiny` and `eps` are the torch
    path's floor of the run scale and its resolution constant.
    """
    N, T, D = Y.shape
    lib = _library(D, delay, K)
    if lib is None:
        return None
    Y = np.ascontiguousarray(Y, dtype=np.float64)
    A = np.empty((N, K, K))
    scratch = np.empty(T * D)
    bad = lib.kp_dmd_ahat(as_void_p(Y, Y.shape, "Y"), N, T, tiny, eps,
                          as_void_p(scratch, scratch.shape, "scratch"),
                          as_void_p(A, A.shape, "Ahat"))
    redo = np.isnan(A).any(axis=(1, 2)) if bad else None
    return A, redo
