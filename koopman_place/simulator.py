"""Compiled fixed-step simulation of a ControlSystem, with an MLP policy in the loop.

This is the fast path of the training engine. The plant's RK4
discretisation (with the system's input and state clipping) and the
policy's forward pass are generated as C code by CasADi; a small driver
advances all runs over all time steps in one call. CVODES
(:meth:`systems.ControlSystem.simulate`) stays the reference, and the tests
check that both agree to 1e-6 over 200 steps.
"""

import ctypes

import casadi as ca
import numpy as np

from systems.core import SimulationError

from . import _compiled
from .nn import mlp_casadi, n_layer_params

__all__ = ["FastSimulator", "fast_simulator"]

#: C helpers every compiled driver uses: work memory of the CasADi functions, and zeros.
DRIVER_MEMORY = r"""
typedef int (*kp_work_fun)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

typedef struct { const casadi_real** arg; casadi_real** res; casadi_int* iw; casadi_real* w; } kp_mem;

static int kp_alloc(kp_mem* m, kp_work_fun* works, int n_works) {
  casadi_int a = 0, r = 0, i = 0, w = 0;
  for (int k = 0; k < n_works; ++k) {
    casadi_int sa, sr, si, sw;
    works[k](&sa, &sr, &si, &sw);
    if (sa > a) a = sa; if (sr > r) r = sr; if (si > i) i = si; if (sw > w) w = sw;
  }
  m->arg = (const casadi_real**) calloc(a + 1, sizeof(casadi_real*));
  m->res = (casadi_real**) calloc(r + 1, sizeof(casadi_real*));
  m->iw = (casadi_int*) calloc(i + 1, sizeof(casadi_int));
  m->w = (casadi_real*) calloc(w + 1, sizeof(casadi_real));
  return !(m->arg && m->res && m->iw && m->w);
}

static void kp_free(kp_mem* m) { free((void*) m->arg); free(m->res); free(m->iw); free(m->w); }

static const casadi_real kp_zeros[KP_MAXDIM] = {0};
"""

_DRIVER = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* Status of a driver whose state went non-finite; bad[0], bad[1] = run, step. */
#define KP_NONFINITE 77

static int kp_finite(const casadi_real* x) {
  for (int i = 0; i < KP_NX; ++i) if (!isfinite(x[i])) return 0;
  return 1;
}

typedef int (*kp_fun)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
""" + DRIVER_MEMORY + r"""

/* x (N, n), u (N, J) -> xn (N, n): one sample time of N runs. */
int kp_step(casadi_int N, const casadi_real* x, const casadi_real* u, casadi_real* xn,
            casadi_int* bad) {
  kp_mem m; kp_work_fun works[1] = {ol_step_work};
  if (kp_alloc(&m, works, 1)) return -1;
  int flag = 0;
  for (casadi_int r = 0; r < N && !flag; ++r) {
    m.arg[0] = x + r * KP_NX; m.arg[1] = u + r * KP_NU; m.res[0] = xn + r * KP_NX;
    flag = ol_step(m.arg, m.res, m.iw, m.w, 0);
    if (!flag && !kp_finite(xn + r * KP_NX)) { bad[0] = r; bad[1] = 0; flag = KP_NONFINITE; }
  }
  kp_free(&m);
  return flag;
}

/* x0 (N, n), U (N, T-1, J) -> X (N, T, n) */
int kp_open_loop(casadi_int N, casadi_int T, const casadi_real* x0, const casadi_real* U,
                 casadi_real* X, casadi_int* bad) {
  kp_mem m; kp_work_fun works[1] = {ol_step_work};
  if (kp_alloc(&m, works, 1)) return -1;
  int flag = 0;
  for (casadi_int r = 0; r < N && !flag; ++r) {
    casadi_real* Xr = X + r * T * KP_NX;
    memcpy(Xr, x0 + r * KP_NX, KP_NX * sizeof(casadi_real));
    for (casadi_int t = 0; t + 1 < T && !flag; ++t) {
      m.arg[0] = Xr + t * KP_NX; m.arg[1] = U + (r * (T - 1) + t) * KP_NU;
      m.res[0] = Xr + (t + 1) * KP_NX;
      flag = ol_step(m.arg, m.res, m.iw, m.w, 0);
      if (!flag && !kp_finite(Xr + (t + 1) * KP_NX)) { bad[0] = r; bad[1] = t; flag = KP_NONFINITE; }
    }
  }
  kp_free(&m);
  return flag;
}

/* x (M, n), ey (M, D) or NULL -> y (M, D) = h(x) + ey */
int kp_measure(casadi_int M, const casadi_real* x, const casadi_real* ey, casadi_real* y) {
  kp_mem m; kp_work_fun works[1] = {meas_work};
  if (kp_alloc(&m, works, 1)) return -1;
  int flag = 0;
  for (casadi_int r = 0; r < M && !flag; ++r) {
    m.arg[0] = x + r * KP_NX; m.arg[1] = ey ? ey + r * KP_NY : kp_zeros; m.res[0] = y + r * KP_NY;
    flag = meas(m.arg, m.res, m.iw, m.w, 0);
  }
  kp_free(&m);
  return flag;
}
"""

_DRIVER_CLOSED = r"""
/* Closed loop: y_t = h(x_t) + ey_t, u_t = mlp(theta_p, y_t) + eu_t, x_{t+1} = rk4(x_t, clip(u_t)).
   x0 (N, n); ey (N, T, D) or NULL; eu (N, T-1, J) or NULL; theta (P, n_theta); pidx (N,) in [0, P).
   Outputs X (N, T, n), Y (N, T, D), U (N, T-1, J): U is u_t before clipping. */
int kp_closed_loop(casadi_int N, casadi_int T, const casadi_real* x0, const casadi_real* ey,
                   const casadi_real* eu, const casadi_real* theta, const casadi_int* pidx,
                   casadi_real* X, casadi_real* Y, casadi_real* U, casadi_int* bad) {
  kp_mem m; kp_work_fun works[2] = {cl_step_work, meas_work};
  if (kp_alloc(&m, works, 2)) return -1;
  int flag = 0;
  for (casadi_int r = 0; r < N && !flag; ++r) {
    const casadi_real* th = theta + pidx[r] * KP_NTHETA;
    casadi_real* Xr = X + r * T * KP_NX;
    memcpy(Xr, x0 + r * KP_NX, KP_NX * sizeof(casadi_real));
    for (casadi_int t = 0; t + 1 < T && !flag; ++t) {
      m.arg[0] = Xr + t * KP_NX;
      m.arg[1] = ey ? ey + (r * T + t) * KP_NY : kp_zeros;
      m.arg[2] = eu ? eu + (r * (T - 1) + t) * KP_NU : kp_zeros;
      m.arg[3] = th;
      m.res[0] = Xr + (t + 1) * KP_NX;
      m.res[1] = Y + (r * T + t) * KP_NY;
      m.res[2] = U + (r * (T - 1) + t) * KP_NU;
      flag = cl_step(m.arg, m.res, m.iw, m.w, 0);
      if (!flag && !kp_finite(Xr + (t + 1) * KP_NX)) { bad[0] = r; bad[1] = t; flag = KP_NONFINITE; }
    }
    m.arg[0] = Xr + (T - 1) * KP_NX;
    m.arg[1] = ey ? ey + (r * T + T - 1) * KP_NY : kp_zeros;
    m.res[0] = Y + (r * T + T - 1) * KP_NY;
    if (!flag) flag = meas(m.arg, m.res, m.iw, m.w, 0);
  }
  kp_free(&m);
  return flag;
}
"""

_DRIVER_LANES = r"""
/* Shared by the lane drivers. A group is runs g .. g + n_real - 1 in lanes 0 .. n_real - 1; a
   last partial group is padded with copies of its first run, whose outputs go to scratch. */
typedef struct {
  casadi_real x[KP_NX * KP_LANES], ey[KP_NY * KP_LANES], eu[KP_NU * KP_LANES];
  casadi_real pad_x[KP_NX], pad_y[KP_NY], pad_u[KP_NU];
  casadi_real* theta;            /* (KP_NTHETA, KP_LANES), lane-major */
  casadi_int first[KP_LANES];    /* first non-finite step of each lane, or -1 */
  int any_bad;
} kp_group;

/* Start a group: x0 into X, the lanes' parameters, zero noise where there is none. */
static int kp_group_start(kp_group* q, casadi_int g, casadi_int N, casadi_int T,
                          const casadi_real* x0, const casadi_real* ey, const casadi_real* eu,
                          const casadi_real* theta, const casadi_int* pidx, casadi_real* X) {
  int n_real = (int) (N - g < KP_LANES ? N - g : KP_LANES);
  for (int l = 0; l < KP_LANES; ++l) {
    casadi_int r = g + (l < n_real ? l : 0);
    if (l < n_real) memcpy(X + r * T * KP_NX, x0 + r * KP_NX, KP_NX * sizeof(casadi_real));
    const casadi_real* th = theta + pidx[r] * KP_NTHETA;
    for (int j = 0; j < KP_NTHETA; ++j) q->theta[j * KP_LANES + l] = th[j];
    q->first[l] = -1;
  }
  if (!ey) for (int j = 0; j < KP_NY * KP_LANES; ++j) q->ey[j] = 0;
  if (!eu) for (int j = 0; j < KP_NU * KP_LANES; ++j) q->eu[j] = 0;
  q->any_bad = 0;
  return n_real;
}

/* Step t of a group: gather x_t, ey_t, eu_t lane-major; res[0..3L) -> x_{t+1}, y_t, u_t. */
static void kp_group_io(kp_group* q, casadi_int g, int n_real, casadi_int t, casadi_int T,
                        const casadi_real* ey, const casadi_real* eu, casadi_real* X,
                        casadi_real* Y, casadi_real* U, casadi_real** res) {
  for (int l = 0; l < KP_LANES; ++l) {
    int real = l < n_real;
    casadi_int r = g + (real ? l : 0);
    casadi_real* Xr = X + r * T * KP_NX;
    const casadi_real* xt = Xr + t * KP_NX;
    for (int j = 0; j < KP_NX; ++j) q->x[j * KP_LANES + l] = xt[j];
    if (ey) { const casadi_real* e = ey + (r * T + t) * KP_NY;
              for (int j = 0; j < KP_NY; ++j) q->ey[j * KP_LANES + l] = e[j]; }
    if (eu) { const casadi_real* e = eu + (r * (T - 1) + t) * KP_NU;
              for (int j = 0; j < KP_NU; ++j) q->eu[j * KP_LANES + l] = e[j]; }
    res[l] = real ? Xr + (t + 1) * KP_NX : q->pad_x;
    res[KP_LANES + l] = real ? Y + (r * T + t) * KP_NY : q->pad_y;
    res[2 * KP_LANES + l] = real ? U + (r * (T - 1) + t) * KP_NU : q->pad_u;
  }
}

/* After step t: note each real lane's first non-finite state. */
static void kp_group_check(kp_group* q, int n_real, casadi_int t, casadi_real** res) {
  for (int l = 0; l < n_real; ++l)
    if (q->first[l] < 0 && !kp_finite(res[l])) { q->first[l] = t; q->any_bad = 1; }
}

/* At the end of a group: the lowest non-finite run and its first step, as the one-run driver
   reports them (earlier groups were finite). */
static int kp_group_report(const kp_group* q, casadi_int g, int n_real, casadi_int* bad) {
  if (!q->any_bad) return 0;
  for (int l = 0; l < n_real; ++l)
    if (q->first[l] >= 0) { bad[0] = g + l; bad[1] = q->first[l]; return KP_NONFINITE; }
  return 0;
}

/* y_{T-1} = h(x_{T-1}) + ey_{T-1} of runs 0 .. N-1. */
static int kp_measure_last(casadi_int N, casadi_int T, const casadi_real* X,
                           const casadi_real* ey, casadi_real* Y) {
  kp_mem m; kp_work_fun works[1] = {meas_work};
  if (kp_alloc(&m, works, 1)) return -1;
  int flag = 0;
  for (casadi_int r = 0; r < N && !flag; ++r) {
    m.arg[0] = X + (r * T + T - 1) * KP_NX;
    m.arg[1] = ey ? ey + (r * T + T - 1) * KP_NY : kp_zeros;
    m.res[0] = Y + (r * T + T - 1) * KP_NY;
    flag = meas(m.arg, m.res, m.iw, m.w, 0);
  }
  kp_free(&m);
  return flag;
}

/* The closed loop of kp_closed_loop, KP_LANES runs at a time (cl_step_lanes). Same arguments and
   outputs; bitwise the same numbers. A group whose state goes non-finite is run to its end, so
   that the reported run and step are those of the one-run driver. */
int kp_closed_loop_lanes(casadi_int N, casadi_int T, const casadi_real* x0, const casadi_real* ey,
                         const casadi_real* eu, const casadi_real* theta, const casadi_int* pidx,
                         casadi_real* X, casadi_real* Y, casadi_real* U, casadi_int* bad) {
  kp_group q;
  q.theta = (casadi_real*) malloc(sizeof(casadi_real) * KP_NTHETA * KP_LANES);
  if (!q.theta) return -1;
  const casadi_real* in[4] = {q.x, q.ey, q.eu, q.theta};
  casadi_real* res[3 * KP_LANES];
  int flag = 0;
  for (casadi_int g = 0; g < N && !flag; g += KP_LANES) {
    int n_real = kp_group_start(&q, g, N, T, x0, ey, eu, theta, pidx, X);
    for (casadi_int t = 0; t + 1 < T; ++t) {
      kp_group_io(&q, g, n_real, t, T, ey, eu, X, Y, U, res);
      cl_step_lanes(in, res);
      kp_group_check(&q, n_real, t, res);
    }
    flag = kp_group_report(&q, g, n_real, bad);
  }
  free(q.theta);
  return flag ? flag : kp_measure_last(N, T, X, ey, Y);
}
"""

_DRIVER_SCORE = r"""
/* kp_closed_loop_lanes that also accumulates each run's discounted score: S (N, NTHETA + 1) with
   S[r, :NTHETA] = sum_t gamma^(T-2-t) dmean_t/dtheta^T (eu_t / sigma^2) and S[r, NTHETA] =
   sum_t gamma^(T-2-t) log N(u_t; mean_t, sigma^2) up to its constant; c = (gamma, 1/sigma^2 per
   input). */
int kp_closed_loop_score(casadi_int N, casadi_int T, const casadi_real* x0, const casadi_real* ey,
                         const casadi_real* eu, const casadi_real* theta, const casadi_int* pidx,
                         const casadi_real* c, casadi_real* X, casadi_real* Y, casadi_real* U,
                         casadi_real* S, casadi_int* bad) {
  enum { L = KP_LANES, NS = KP_NTHETA + 1 };
  kp_group q;
  casadi_real cin[(KP_NU + 1) * L];
  q.theta = (casadi_real*) malloc(sizeof(casadi_real) * (KP_NTHETA + 2 * NS) * L);
  if (!q.theta) return -1;
  casadi_real* Sa = q.theta + KP_NTHETA * L;
  casadi_real* Sb = Sa + NS * L;
  for (int j = 0; j <= KP_NU; ++j) for (int l = 0; l < L; ++l) cin[j * L + l] = c[j];
  const casadi_real* in[6] = {q.x, q.ey, q.eu, q.theta, Sa, cin};
  casadi_real* res[4 * L];
  int flag = 0;
  for (casadi_int g = 0; g < N && !flag; g += L) {
    int n_real = kp_group_start(&q, g, N, T, x0, ey, eu, theta, pidx, X);
    for (int j = 0; j < NS * L; ++j) Sa[j] = 0;
    casadi_real* Scur = Sa;
    casadi_real* Snext = Sb;
    for (casadi_int t = 0; t + 1 < T; ++t) {
      kp_group_io(&q, g, n_real, t, T, ey, eu, X, Y, U, res);
      in[4] = Scur;
      res[3 * L] = Snext;
      cl_score_lanes(in, res);
      casadi_real* sw = Scur; Scur = Snext; Snext = sw;
      kp_group_check(&q, n_real, t, res);
    }
    flag = kp_group_report(&q, g, n_real, bad);
    for (int l = 0; l < n_real && !flag; ++l)
      for (int j = 0; j < NS; ++j) S[(g + l) * NS + j] = Scur[j * L + l];
  }
  free(q.theta);
  return flag ? flag : kp_measure_last(N, T, X, ey, Y);
}
"""


#: Runs advanced together by the compiled closed loop (0 or 1: one run at a time).
LANES = 8


class FastSimulator:
    """Compiled RK4 simulator of a plant, optionally closing the loop with an MLP policy.

    Parameters
    ----------
    plant : systems.ControlSystem
    layer_sizes : sequence of int, optional
        Widths ``(D, hidden..., J)`` of the ReLU policy evaluated inside the
        loop (see :mod:`koopman_place.nn`). Without it only open-loop
        simulation is available.
    substeps : int, optional
        RK4 steps per sample time; ``plant.rk4_substeps`` by default.
    lanes : int, optional
        Runs the compiled closed loop advances together (:data:`LANES` by
        default; 1 advances one run at a time). The numbers are bitwise the
        same for every value; more lanes hide the latency of each step's
        chain of operations (see :func:`koopman_place._compiled.lane_source`).
    score : bool, default False
        Also compile :meth:`closed_loop_score`, the closed loop that
        accumulates each run's discounted score function (the REINFORCE
        gradient's per-run factor). Needs a C compiler and ``lanes > 1``;
        :attr:`score` says whether it is available.

    Raises
    ------
    systems.core.SimulationError
        From the simulation methods, when a state goes non-finite (diverging
        or NaN dynamics); the message names the run and the step.

    Notes
    -----
    Arrays are ``(N, T, D)``. The compiled library is cached on disk (see
    :func:`koopman_place._compiled.cache_dir`); without a C compiler the same
    functions run on CasADi's virtual machine (``backend == "casadi-vm"``).

    Examples
    --------
    >>> import numpy as np, systems
    >>> sim = FastSimulator(systems.vanderpol())
    >>> X = sim.open_loop(np.array([[1.0, 0.0]]), np.zeros((1, 9, 1)))
    >>> X.shape
    (1, 10, 2)
    """

    def __init__(self, plant, layer_sizes=None, substeps=None, lanes=None, score=False):
        lanes = LANES if lanes is None else int(lanes)
        self.plant = plant
        self.substeps = plant.rk4_substeps if substeps is None else int(substeps)
        n, D, J = plant.n_states, plant.n_outputs, plant.n_inputs
        # The plant's dimensions, read once: each read of them asks CasADi.
        self._dims = (n, D, J)
        self.layer_sizes = None
        if layer_sizes is not None:
            layer_sizes = tuple(int(s) for s in layer_sizes)
            if layer_sizes[0] != D or layer_sizes[-1] != J:
                raise ValueError(f"layer_sizes must start with D={D} and end with J={J}, "
                                 f"got {layer_sizes}")
            self.layer_sizes = layer_sizes
        self.n_theta = n_layer_params(self.layer_sizes) if self.layer_sizes else 0

        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", J)
        ey = ca.SX.sym("ey", D)
        y = plant.output_function()(x) + ey
        functions = [ca.Function("ol_step", [x, u], [plant.rk4_expression(x, u, self.substeps)]),
                     ca.Function("meas", [x, ey], [y])]
        if self.layer_sizes:
            eu = ca.SX.sym("eu", J)
            theta = ca.SX.sym("theta", self.n_theta)
            u_cl = mlp_casadi(theta, self.layer_sizes, y) + eu
            x_next = plant.rk4_expression(x, u_cl, self.substeps)
            functions.append(ca.Function("cl_step", [x, ey, eu, theta], [x_next, y, u_cl]))
        self._functions = {f.name(): f for f in functions}
        defines = (f"#define KP_NX {n}\n#define KP_NY {D}\n#define KP_NU {J}\n"
                   f"#define KP_NTHETA {max(self.n_theta, 1)}\n#define KP_MAXDIM {max(n, D, J)}\n")
        driver = defines + _DRIVER + (_DRIVER_CLOSED if self.layer_sizes else "")
        self.lanes = 1
        self.score = False
        if self.layer_sizes and lanes > 1:
            lane_code = _compiled.lane_source(functions[-1], lanes, "cl_step_lanes")
            if lane_code is not None:
                self.lanes = int(lanes)
                driver += (f"#define KP_LANES {self.lanes}\n" + _compiled.lane_helpers(self.lanes)
                           + lane_code + _DRIVER_LANES)
                if score:
                    score_code = _compiled.lane_source(
                        self._score_function(x, ey, eu, theta, y, u_cl, x_next), lanes,
                        "cl_score_lanes", lane_major_outputs=(3,))
                    if score_code is not None:
                        self.score = True
                        driver += score_code + _DRIVER_SCORE
        self._lib = _compiled.build_library(functions, driver)
        self.backend = "compiled" if self._lib is not None else "casadi-vm"
        self._maps = {}
        self._score_constants = None

    def _score_function(self, x, ey, eu, theta, y, u_cl, x_next):
        """``(x, ey, eu, theta, S, c) -> (x_next, y, u, S_next)`` of :meth:`closed_loop_score`."""
        J = self.plant.n_inputs
        S = ca.SX.sym("S", self.n_theta + 1)
        c = ca.SX.sym("c", J + 1)
        # The derivative of ReLU at 0 is torch's 0 (CasADi's fmax would give 0.5).
        mean = mlp_casadi(theta, self.layer_sizes, y, relu=lambda h: ca.if_else(h > 0, h, 0))
        weight = eu * c[1:]
        score = ca.jtimes(mean, theta, weight, True)
        logp = -0.5 * ca.dot(eu * eu, c[1:])
        S_next = c[0] * S + ca.vertcat(score, logp)
        return ca.Function("cl_score", [x, ey, eu, theta, S, c], [x_next, y, u_cl, S_next])

    def __repr__(self):
        return (f"FastSimulator(plant={self.plant.name!r}, layer_sizes={self.layer_sizes}, "
                f"substeps={self.substeps}, backend={self.backend!r})")

    # --------------------------------------------------------------- helpers
    def _mapped(self, name, n):
        key = (name, n)
        if key not in self._maps:
            self._maps[key] = self._functions[name].map(n)
        return self._maps[key]

    def _check(self, flag, what, bad=None):
        if flag == 77 and bad is not None:
            self._nonfinite(int(bad[0]), int(bad[1]), what)
        if flag != 0:
            raise RuntimeError(f"compiled {what} failed with status {flag}")

    def _nonfinite(self, run, step, what):
        raise SimulationError(
            f"{what} of {self.plant.name!r}: the state of run {run} went non-finite at step "
            f"{step} (t = {step} -> {step + 1}; diverging or NaN dynamics)", run=run, step=step)

    def _check_finite(self, X, what):
        """The VM path's counterpart of the driver's check: X is (N, T, n)."""
        bad = ~np.isfinite(X).all(axis=2)
        if bad.any():
            run, t1 = (int(v) for v in np.argwhere(bad)[0])
            self._nonfinite(run, t1 - 1, what)

    # ------------------------------------------------------------ open loop
    def step(self, x, u):
        """One sample time of N runs: ``x (N, n)``, ``u (N, J)`` -> ``(N, n)`` (u clipped, x clipped)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        u = np.ascontiguousarray(u, dtype=np.float64)
        N = x.shape[0]
        if self._lib is None:
            xn = np.asarray(self._mapped("ol_step", N)(x.T, u.T)).T.reshape(N, -1).copy()
            self._check_finite(np.stack([x, xn], axis=1), "step")
            return xn
        xn = np.empty_like(x)
        p = self.plant
        bad = np.zeros(2, dtype=np.int64)
        self._check(self._lib.kp_step(
            _ll(N), _compiled.as_c(x, (N, p.n_states), "x"),
            _compiled.as_c(u, (N, p.n_inputs), "u"), _compiled.as_c(xn, x.shape, "xn"),
            _compiled.as_c(bad, (2,), "bad", np.int64)), "step", bad)
        return xn

    def open_loop(self, x0, U):
        """Simulate under zero-order-hold controls: ``x0 (N, n)``, ``U (N, T-1, J)`` -> ``X (N, T, n)``."""
        p = self.plant
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        U = np.ascontiguousarray(U, dtype=np.float64)
        N, T = x0.shape[0], U.shape[1] + 1
        X = np.empty((N, T, p.n_states))
        if self._lib is None:
            X[:, 0] = x0
            for t in range(T - 1):
                X[:, t + 1] = np.asarray(self._mapped("ol_step", N)(X[:, t].T, U[:, t].T)).T
            self._check_finite(X, "open loop")
            return X
        bad = np.zeros(2, dtype=np.int64)
        self._check(self._lib.kp_open_loop(
            _ll(N), _ll(T), _compiled.as_c(x0, (N, p.n_states), "x0"),
            _compiled.as_c(U, (N, T - 1, p.n_inputs), "U"), _compiled.as_c(X, X.shape, "X"),
            _compiled.as_c(bad, (2,), "bad", np.int64)),
            "open loop", bad)
        return X

    def measure(self, X, E=None):
        """``h(X) + E`` for states ``(..., n)`` and noise ``(..., D)``."""
        p = self.plant
        X = np.ascontiguousarray(X, dtype=np.float64)
        lead = X.shape[:-1]
        M = int(np.prod(lead))
        x = X.reshape(M, p.n_states)
        e = None if E is None else np.ascontiguousarray(E, dtype=np.float64).reshape(M, p.n_outputs)
        if self._lib is None:
            f = self._mapped("meas", M)
            y = np.asarray(f(x.T, np.zeros((p.n_outputs, M)) if e is None else e.T)).T
            return y.reshape(*lead, p.n_outputs).copy()
        y = np.empty((M, p.n_outputs))
        self._check(self._lib.kp_measure(
            _ll(M), _compiled.as_c(x, x.shape, "X"),
            None if e is None else _compiled.as_c(e, e.shape, "E"),
            _compiled.as_c(y, y.shape, "Y")), "measurement")
        return y.reshape(*lead, p.n_outputs)

    # ---------------------------------------------------------- closed loop
    def closed_loop(self, x0, theta, T, policy_index=None, ey=None, eu=None):
        """Closed-loop runs of MLP policies, all runs and steps in one compiled call.

        Parameters
        ----------
        x0 : numpy.ndarray, shape (N, n)
        theta : numpy.ndarray, shape (P, n_theta)
            Flattened policy parameters (:func:`koopman_place.nn.flatten_layers`).
        T : int
            Number of samples per run.
        policy_index : numpy.ndarray of int64, shape (N,), optional
            Which policy drives each run; all runs use policy 0 by default.
        ey : numpy.ndarray, shape (N, T, D), optional
            Measurement noise (zero if omitted).
        eu : numpy.ndarray, shape (N, T-1, J), optional
            Additive exploration noise on the policy output (zero if omitted).

        Returns
        -------
        Y : numpy.ndarray, shape (N, T, D)
        U : numpy.ndarray, shape (N, T-1, J)
            The policy's (noisy) outputs before clipping; the plant applied
            ``plant.clip_input(U)``.
        X : numpy.ndarray, shape (N, T, n)
        """
        if not self.layer_sizes:
            raise RuntimeError("this FastSimulator was built without a policy (layer_sizes)")
        x0, theta, policy_index, ey, eu, X, Y, U = self._loop_arrays(x0, theta, T, policy_index,
                                                                     ey, eu)
        if self._lib is None:
            return self._closed_loop_vm(x0, theta, T, policy_index, ey, eu, X, Y, U)
        driver = self._lib.kp_closed_loop_lanes if self.lanes > 1 else self._lib.kp_closed_loop
        bad = np.zeros(2, dtype=np.int64)
        c = _compiled.as_c
        self._check(driver(*self._loop_pointers(x0, theta, T, policy_index, ey, eu, X, Y, U),
                           c(X, X.shape, "X"), c(Y, Y.shape, "Y"), c(U, U.shape, "U"),
                           c(bad, (2,), "bad", np.int64)), "closed loop", bad)
        return Y, U, X

    def _loop_arrays(self, x0, theta, T, policy_index, ey, eu):
        """Checked, contiguous inputs of the closed loop and its empty outputs X, Y, U."""
        n, D, J = self._dims
        x0 = np.ascontiguousarray(x0, dtype=np.float64)
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        N = x0.shape[0]
        if theta.ndim != 2 or theta.shape[1] != self.n_theta:
            raise ValueError(f"theta must have shape (P, {self.n_theta}), got {theta.shape}")
        if policy_index is None:
            policy_index = np.zeros(N, dtype=np.int64)
        policy_index = np.ascontiguousarray(policy_index, dtype=np.int64)
        if policy_index.shape != (N,) or (N and (policy_index.min() < 0
                                                 or policy_index.max() >= theta.shape[0])):
            raise ValueError(f"policy_index must have shape ({N},) with values in "
                             f"[0, {theta.shape[0]})")
        ey = None if ey is None else np.ascontiguousarray(ey, dtype=np.float64)
        eu = None if eu is None else np.ascontiguousarray(eu, dtype=np.float64)
        return (x0, theta, policy_index, ey, eu, np.empty((N, T, n)), np.empty((N, T, D)),
                np.empty((N, T - 1, J)))

    def _loop_pointers(self, x0, theta, T, pidx, ey, eu, X, Y, U):
        """The leading arguments ``N, T, x0, ey, eu, theta, pidx`` of the compiled drivers."""
        n, D, J = self._dims
        N = x0.shape[0]
        c = _compiled.as_void_p
        return (_ll(N), _ll(T), c(x0, (N, n), "x0"),
                None if ey is None else c(ey, (N, T, D), "ey"),
                None if eu is None else c(eu, (N, T - 1, J), "eu"),
                c(theta, theta.shape, "theta"), c(pidx, (N,), "policy_index", np.int64))

    def closed_loop_score(self, x0, theta, T, gamma, sigma, policy_index=None, ey=None, eu=None):
        """:meth:`closed_loop` that also returns each run's discounted score function.

        With exploration noise ``eu`` (``u_t = mean_theta(y_t) + eu_t``),
        ``S[r, :n_theta] = sum_t gamma^(T-2-t) (d mean_theta(y_t) / d theta)^T
        (eu_t / sigma^2)``, the gradient of ``sum_t gamma^(T-2-t) log N(u_t;
        mean_theta(y_t), sigma^2)`` with ``u_t`` held fixed, and
        ``S[r, n_theta]`` is that sum of log-densities (without their
        constant). The REINFORCE gradient of a batch is then a weighted sum
        of the rows of S, with no second pass over the runs. The ReLU
        derivative at 0 is 0, as in torch.

        Parameters
        ----------
        x0, theta, T, policy_index, ey, eu :
            As :meth:`closed_loop`.
        gamma : float
            Discount factor.
        sigma : float or array_like, shape (J,)
            Exploration standard deviation per input.

        Returns
        -------
        Y, U, X :
            As :meth:`closed_loop`, bitwise.
        S : numpy.ndarray, shape (N, n_theta + 1)
        """
        if not self.score:
            raise RuntimeError("this FastSimulator has no compiled score (build it with score=True "
                               "and a C compiler)")
        x0, theta, policy_index, ey, eu, X, Y, U = self._loop_arrays(x0, theta, T, policy_index,
                                                                     ey, eu)
        J = self._dims[2]
        if not (type(sigma) is np.ndarray and sigma.shape == (J,) and sigma.dtype == np.float64):
            sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (J,))
        key = (float(gamma), sigma.tobytes())
        if self._score_constants is None or self._score_constants[0] != key:
            # The trainer passes the same gamma and sigma every epoch.
            c_arr = np.ascontiguousarray(np.concatenate([[float(gamma)], 1.0 / sigma ** 2]))
            self._score_constants = (key, c_arr, _compiled.as_c(c_arr, (J + 1,), "c"))
        S = np.empty((x0.shape[0], self.n_theta + 1))
        bad = np.zeros(2, dtype=np.int64)
        # X, Y, U, S and bad were made here, C-contiguous of the right shapes.
        self._check(self._lib.kp_closed_loop_score(
            *self._loop_pointers(x0, theta, T, policy_index, ey, eu, X, Y, U),
            self._score_constants[2], _ptr(X), _ptr(Y), _ptr(U), _ptr(S), _ptr(bad)),
            "closed loop", bad)
        return Y, U, X, S

    def _closed_loop_vm(self, x0, theta, T, pidx, ey, eu, X, Y, U):
        N = x0.shape[0]
        f = self._mapped("cl_step", N)
        th = theta[pidx].T
        X[:, 0] = x0
        zy = np.zeros((N, self.plant.n_outputs))
        zu = np.zeros((N, self.plant.n_inputs))
        for t in range(T - 1):
            xn, y, u = f(X[:, t].T, (zy if ey is None else ey[:, t]).T,
                         (zu if eu is None else eu[:, t]).T, th)
            X[:, t + 1] = np.asarray(xn).T
            Y[:, t] = np.asarray(y).T
            U[:, t] = np.asarray(u).T
        self._check_finite(X, "closed loop")
        Y[:, T - 1] = self.measure(X[:, T - 1], None if ey is None else ey[:, T - 1])
        return Y, U, X


def _ll(v):
    return ctypes.c_longlong(int(v))


def _ptr(array):
    """Pointer to the data of an array known to be C-contiguous of the right dtype and shape."""
    return ctypes.c_void_p(array.ctypes.data)


def fast_simulator(plant, layer_sizes=None, substeps=None, score=False):
    """A cached :class:`FastSimulator` for `plant` (one per layer layout and substep count).

    The cache lives on the plant object, so it is freed with the plant (a
    global weak-key cache would keep every plant alive through its
    simulators, which refer back to it).
    """
    per_plant = plant.__dict__.setdefault("_koopman_place_simulators", {})
    key = (None if layer_sizes is None else tuple(int(s) for s in layer_sizes), substeps,
           bool(score))
    if key not in per_plant:
        per_plant[key] = FastSimulator(plant, layer_sizes, substeps, score=bool(score))
    return per_plant[key]
