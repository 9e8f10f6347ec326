"""A compiled epoch of the SN fit's minibatch Adam: the loss, its gradient and the Adam step in C.

Private to :mod:`koopman_place._sn_solvers`. The numpy/torch gradient of
:class:`~koopman_place._sn_solvers._SNGradient` costs about forty library
calls per minibatch step, and at these sizes (128 windows, hidden 8) the calls,
not the arithmetic, are most of the fit. Here one call runs a whole epoch:
every minibatch's forward pass, backward pass and Adam update, on the
sequences themselves (a window is read where it lies, not copied). A second
entry point, :class:`CompiledSNValue`, runs the forward pass alone over
every window of the held-out sequences: the held-out loss of each epoch,
about six times faster than the numpy loss of whole sequences.

The windows are processed ``LANES`` at a time, one per element of a GCC/Clang
vector, so the arithmetic of eight windows is one vector instruction; a last
partial group is padded and masked out. The algorithm is that of
:class:`_SNGradient` and :class:`_FlatAdam`, the same minibatches, the same
Adam formula in the same order; only the summation order of the gradient
over the windows differs, so a fit agrees with the numpy kernel to rounding,
not to the last bit.
"""

import ctypes

import numpy as np

from ._compiled import as_void_p, build_library, lane_helpers

LANES = 8

_SOURCE = r"""
#include <math.h>
#define D KP_D
#define K KP_K
#define J KP_J
#define H KP_H
#define L KP_L
#define L1 (L + 1)
#define NP (2 * L + 1)
#define CAB (K + 1 + J)
#define O_W1 0
#define O_W2 (O_W1 + H * (D + 1))
#define O_V1 (O_W2 + K * (H + 1))
#define O_V2 (O_V1 + H * (K + 1))
#define O_AB (O_V2 + D * (H + 1))
#define NTHETA (O_AB + K * CAB)

static inline kp_vec kp_relu(kp_vec s) { return kp_vsel(s > 0.0, s, kp_splat(0.0)); }
static inline kp_vec kp_keep(kp_vec g, kp_vec a) { return kp_vsel(a > 0.0, g, kp_splat(0.0)); }

/* Loss and gradient of the M windows idx[0..M) (window n*W + t starts at sample t of
   sequence n); the gradient is written to grad, the loss returned. With want_grad 0 the
   backward pass is skipped and grad is not touched. */
static inline double kp_sn_loss_grad(const double *Y, const double *U, long long T,
                                     const long long *idx, long long M, const double *th,
                                     double *grad, const int want_grad) {
  /* The loss weights over the M windows: the mean of each term. */
  const double crec = KP_W0 / ((double) M * L1 * D), cpred = KP_W2 / ((double) M * L * D);
  const double clat = KP_W1 / ((double) M * L * K);
  const long long W = T - L;
  const kp_vec zero = kp_splat(0.0);
  kp_vec acc[NTHETA];
  kp_vec lossv = zero;
  for (int i = 0; i < NTHETA; ++i) acc[i] = zero;
  const double *W1 = th + O_W1, *W2 = th + O_W2, *V1 = th + O_V1, *V2 = th + O_V2, *AB = th + O_AB;
  kp_vec *gW1 = acc + O_W1, *gW2 = acc + O_W2, *gV1 = acc + O_V1, *gV2 = acc + O_V2, *gAB = acc + O_AB;
  for (long long b0 = 0; b0 < M; b0 += KP_LANES) {
    kp_vec y[L1][D], u[L][J], mask;
    for (int l = 0; l < KP_LANES; ++l) {
      long long b = b0 + l < M ? b0 + l : b0;
      mask[l] = b0 + l < M ? 1.0 : 0.0;
      long long w = idx[b], n = w / W, t = w % W;
      const double *yp = Y + (n * T + t) * D, *up = U + (n * (T - 1) + t) * J;
      for (int p = 0; p < L1; ++p)
        for (int d = 0; d < D; ++d) y[p][d][l] = yp[p * D + d];
      for (int p = 0; p < L; ++p)
        for (int j = 0; j < J; ++j) u[p][j][l] = up[p * J + j];
    }
    /* Encoder of y_0 .. y_L. */
    kp_vec h[L1][H], g[L1][K];
    for (int p = 0; p < L1; ++p) {
      for (int i = 0; i < H; ++i) {
        kp_vec s = kp_splat(W1[i * (D + 1) + D]);
        for (int d = 0; d < D; ++d) s += W1[i * (D + 1) + d] * y[p][d];
        h[p][i] = kp_relu(s);
      }
      for (int k = 0; k < K; ++k) {
        kp_vec s = kp_splat(W2[k * (H + 1) + H]);
        for (int i = 0; i < H; ++i) s += W2[k * (H + 1) + i] * h[p][i];
        g[p][k] = s;
      }
    }
    /* Latent predictions gh_1 .. gh_L (gh[0] = g_0). */
    kp_vec gh[L1][K];
    for (int k = 0; k < K; ++k) gh[0][k] = g[0][k];
    for (int p = 1; p < L1; ++p)
      for (int k = 0; k < K; ++k) {
        kp_vec s = zero;
        for (int j = 0; j < K; ++j) s += AB[k * CAB + j] * gh[p - 1][j];
        for (int j = 0; j < J; ++j) s += AB[k * CAB + K + 1 + j] * u[p - 1][j];
        gh[p][k] = s;
      }
    /* Decoder of the reconstructions (points 0..L) and the predictions (L+1..2L), and the
       weighted errors: the gradient of the loss in each output. */
    kp_vec q[NP][H], dout[NP][D];
    for (int p = 0; p < NP; ++p) {
      const kp_vec *z = p < L1 ? g[p] : gh[p - L];
      const kp_vec *target = p < L1 ? y[p] : y[p - L];
      const double c = p < L1 ? crec : cpred;
      for (int i = 0; i < H; ++i) {
        kp_vec s = kp_splat(V1[i * (K + 1) + K]);
        for (int k = 0; k < K; ++k) s += V1[i * (K + 1) + k] * z[k];
        q[p][i] = kp_relu(s);
      }
      for (int d = 0; d < D; ++d) {
        kp_vec s = kp_splat(V2[d * (H + 1) + H]);
        for (int i = 0; i < H; ++i) s += V2[d * (H + 1) + i] * q[p][i];
        kp_vec e = (s - target[d]) * mask;
        lossv += e * e * c;
        dout[p][d] = e * (2.0 * c);
      }
    }
    /* Back through the decoder, into the latent points. */
    kp_vec dg[L1][K], dgh[L1][K];
    for (int p = 0; p < NP && want_grad; ++p) {
      const kp_vec *z = p < L1 ? g[p] : gh[p - L];
      kp_vec dq[H];
      for (int d = 0; d < D; ++d) {
        for (int i = 0; i < H; ++i) gV2[d * (H + 1) + i] += dout[p][d] * q[p][i];
        gV2[d * (H + 1) + H] += dout[p][d];
      }
      for (int i = 0; i < H; ++i) {
        kp_vec s = zero;
        for (int d = 0; d < D; ++d) s += V2[d * (H + 1) + i] * dout[p][d];
        dq[i] = kp_keep(s, q[p][i]);
        for (int k = 0; k < K; ++k) gV1[i * (K + 1) + k] += dq[i] * z[k];
        gV1[i * (K + 1) + K] += dq[i];
      }
      kp_vec *dz = p < L1 ? dg[p] : dgh[p - L];
      for (int k = 0; k < K; ++k) {
        kp_vec s = zero;
        for (int i = 0; i < H; ++i) s += V1[i * (K + 1) + k] * dq[i];
        dz[k] = s;
      }
    }
    /* The latent prediction errors gh_l - g_l, l = 1..L. */
    for (int p = 1; p < L1; ++p)
      for (int k = 0; k < K; ++k) {
        kp_vec e = (gh[p][k] - g[p][k]) * mask;
        lossv += e * e * clat;
        if (!want_grad) continue;
        kp_vec de = e * (2.0 * clat);
        dgh[p][k] += de;
        dg[p][k] -= de;
      }
    if (!want_grad) continue;
    /* Back through the prediction steps; gh_0 is g_0. */
    for (int p = L; p >= 1; --p) {
      for (int k = 0; k < K; ++k) {
        for (int j = 0; j < K; ++j) gAB[k * CAB + j] += dgh[p][k] * gh[p - 1][j];
        for (int j = 0; j < J; ++j) gAB[k * CAB + K + 1 + j] += dgh[p][k] * u[p - 1][j];
      }
      for (int j = 0; j < K; ++j) {
        kp_vec s = zero;
        for (int k = 0; k < K; ++k) s += AB[k * CAB + j] * dgh[p][k];
        if (p > 1) dgh[p - 1][j] += s; else dg[0][j] += s;
      }
    }
    /* Back through the encoder. */
    for (int p = 0; p < L1; ++p) {
      for (int k = 0; k < K; ++k) {
        for (int i = 0; i < H; ++i) gW2[k * (H + 1) + i] += dg[p][k] * h[p][i];
        gW2[k * (H + 1) + H] += dg[p][k];
      }
      for (int i = 0; i < H; ++i) {
        kp_vec s = zero;
        for (int k = 0; k < K; ++k) s += W2[k * (H + 1) + i] * dg[p][k];
        kp_vec dh = kp_keep(s, h[p][i]);
        for (int d = 0; d < D; ++d) gW1[i * (D + 1) + d] += dh * y[p][d];
        gW1[i * (D + 1) + D] += dh;
      }
    }
  }
  double loss = 0.0;
  for (int l = 0; l < KP_LANES; ++l) loss += lossv[l];
  if (!want_grad) return loss;
  for (int i = 0; i < NTHETA; ++i) {
    double s = 0.0;
    for (int l = 0; l < KP_LANES; ++l) s += acc[i][l];
    grad[i] = s;
  }
  /* The middle column of [A | 0 | B] meets the decoder's constant input: it stays zero. */
  for (int k = 0; k < K; ++k) grad[O_AB + k * CAB + K] = 0.0;
  return loss;
}

/* One epoch: n_steps minibatches of M windows (order, (n_steps, M)), each a gradient and,
   when the loss and the gradient are finite, an Adam step (the formula and order of
   operations of _FlatAdam; c1, c2 its bias corrections by step number). Returns the sum
   of the minibatch losses. */
double kp_sn_epoch(const double *Y, const double *U, long long T, const long long *order,
                   long long n_steps, long long M, double *theta, double *grad, double *m,
                   double *v, long long *taken, const double *c1, const double *c2,
                   long long n_table, double beta1, double beta2, double eps) {
  double total = 0.0;
  for (long long s = 0; s < n_steps; ++s) {
    double loss = kp_sn_loss_grad(Y, U, T, order + s * M, M, theta, grad, 1);
    total += loss;
    int finite = isfinite(loss);
    for (int i = 0; i < NTHETA && finite; ++i) finite = isfinite(grad[i]);
    if (!finite || *taken >= n_table) continue;
    double a = c1[*taken], bc = c2[*taken];
    *taken += 1;
    for (int i = 0; i < NTHETA; ++i) {
      double gi = grad[i];
      m[i] *= beta1;
      m[i] += gi * (1 - beta1);
      double t2 = gi * gi;
      t2 *= 1 - beta2;
      v[i] *= beta2;
      v[i] += t2;
      double den = sqrt(v[i]);
      den /= bc;
      den += eps;
      double up = m[i] * a;
      up /= den;
      theta[i] -= up;
    }
  }
  return total;
}

/* The loss and gradient alone (for tests and the numpy kernel's cross-check). */
double kp_sn_loss(const double *Y, const double *U, long long T, const long long *idx, long long M,
                  const double *theta, double *grad) {
  return kp_sn_loss_grad(Y, U, T, idx, M, theta, grad, 1);
}

/* The loss alone, without the backward pass: the held-out loss of every window of the
   held-out sequences, once per epoch. */
double kp_sn_value(const double *Y, const double *U, long long T, const long long *idx, long long M,
                   const double *theta) {
  return kp_sn_loss_grad(Y, U, T, idx, M, theta, 0, 0);
}
"""

_LIBS = {}


def sn_kernel(D, K, J, H, L, weights):
    """The compiled SN epoch for these sizes and loss weights, or None without a C compiler.

    The sizes and weights are compiled in as constants (one library per
    combination, cached on disk), so every loop has a fixed trip count.
    """
    key = (int(D), int(K), int(J), int(H), int(L), tuple(float(w) for w in weights))
    if key not in _LIBS:
        w0, w1, w2 = key[5]
        defines = "".join(f"#define KP_{name} {value}\n" for name, value in (
            ("D", key[0]), ("K", key[1]), ("J", key[2]), ("H", key[3]), ("L", key[4]),
            ("LANES", LANES), ("W0", repr(w0)), ("W1", repr(w1)), ("W2", repr(w2))))
        lib = build_library([], defines + lane_helpers(LANES) + _SOURCE)
        if lib is not None:
            lib.kp_sn_epoch.restype = ctypes.c_double
            lib.kp_sn_loss.restype = ctypes.c_double
            ll = ctypes.c_longlong
            p = ctypes.c_void_p
            lib.kp_sn_epoch.argtypes = [p, p, ll, p, ll, ll, p, p, p, p, p, p, p, ll,
                                        ctypes.c_double, ctypes.c_double, ctypes.c_double]
            lib.kp_sn_loss.argtypes = [p, p, ll, p, ll, p, p]
            lib.kp_sn_value.restype = ctypes.c_double
            lib.kp_sn_value.argtypes = [p, p, ll, p, ll, p]
        _LIBS[key] = lib
    return _LIBS[key]


class CompiledSNEpoch:
    """One fit's compiled minibatch Adam on the standardised sequences ``Y (N, T, D)``, ``U (N, T-1, J)``.

    `theta` (flat, length of the SN parameter layout) is updated in place.
    `c1`, `c2` are the Adam bias corrections of steps 1, 2, ... (as
    ``_FlatAdam`` forms them).
    """

    def __init__(self, lib, Y, U, theta, c1, c2, betas=(0.9, 0.999), eps=1e-8):
        self.lib = lib
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        self.U = np.ascontiguousarray(U, dtype=np.float64)
        self.N, self.T, self.D = self.Y.shape
        self.J = self.U.shape[-1]
        self.theta = theta
        self.grad = np.zeros_like(theta)
        self.m = np.zeros_like(theta)
        self.v = np.zeros_like(theta)
        self.taken = np.zeros(1, dtype=np.int64)
        self.c1 = np.ascontiguousarray(c1, dtype=np.float64)
        self.c2 = np.ascontiguousarray(c2, dtype=np.float64)
        self.beta1, self.beta2 = betas
        self.eps = eps

    def epoch(self, order):
        """Run the minibatches ``order (n_steps, M)`` (window indices); the sum of their losses."""
        order = np.ascontiguousarray(order, dtype=np.int64)
        n = self.theta.shape[0]
        return self.lib.kp_sn_epoch(
            as_void_p(self.Y, self.Y.shape, "Y"), as_void_p(self.U, self.U.shape, "U"), self.T,
            as_void_p(order, order.shape, "order", np.int64), order.shape[0], order.shape[1],
            as_void_p(self.theta, (n,), "theta"), as_void_p(self.grad, (n,), "grad"),
            as_void_p(self.m, (n,), "m"), as_void_p(self.v, (n,), "v"),
            as_void_p(self.taken, (1,), "taken", np.int64), as_void_p(self.c1, self.c1.shape, "c1"),
            as_void_p(self.c2, self.c2.shape, "c2"), len(self.c1), self.beta1, self.beta2, self.eps)

    def loss_and_grad(self, idx):
        """The loss of the windows `idx` and its gradient (a new array), without a step."""
        idx = np.ascontiguousarray(idx, dtype=np.int64)
        n = self.theta.shape[0]
        grad = np.zeros(n)
        loss = self.lib.kp_sn_loss(
            as_void_p(self.Y, self.Y.shape, "Y"), as_void_p(self.U, self.U.shape, "U"), self.T,
            as_void_p(idx, idx.shape, "idx", np.int64), len(idx),
            as_void_p(self.theta, (n,), "theta"), as_void_p(grad, (n,), "grad"))
        return loss, grad


class CompiledSNValue:
    """The SN loss of every window of the sequences ``Y (N, T, D)``, ``U (N, T-1, J)`` at
    the flat parameters `theta` (read at each call): the held-out loss of an epoch.

    The forward pass of :class:`CompiledSNEpoch` without its backward pass;
    equal to :class:`~koopman_place._sn_solvers._SNSequenceLoss` to rounding
    (the sums run in another order).
    """

    def __init__(self, lib, Y, U, theta, L):
        self.lib = lib
        self.Y = np.ascontiguousarray(Y, dtype=np.float64)
        self.U = np.ascontiguousarray(U, dtype=np.float64)
        N, self.T, _ = self.Y.shape
        self.idx = np.arange(N * (self.T - L), dtype=np.int64)
        self.theta = theta
        self._args = (as_void_p(self.Y, self.Y.shape, "Y"), as_void_p(self.U, self.U.shape, "U"),
                      self.T, as_void_p(self.idx, self.idx.shape, "idx", np.int64), len(self.idx),
                      as_void_p(theta, theta.shape, "theta"))

    def __call__(self):
        return self.lib.kp_sn_value(*self._args)

