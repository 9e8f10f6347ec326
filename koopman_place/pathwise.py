"""Pathwise (model-based) gradients: differentiate the closed loop through the compiled simulator.

REINFORCE (:mod:`koopman_place.engine`) estimates the gradient of the
eigenvalue error from sampled controls. When the plant is a known CasADi
model, the error can instead be differentiated exactly through the
closed loop. The forward pass is the compiled closed-loop rollout of
:class:`~koopman_place.simulator.FastSimulator` (no exploration noise);
the backward pass is the adjoint of the same discrete steps: CasADi
generates the vector-Jacobian product of one closed-loop step, a C driver
runs it backwards in time over all runs and sums the parameter gradient
per policy. :class:`ClosedLoopFunction` wraps both as a
``torch.autograd.Function`` of the flattened policy parameters, so the
gradient reaches ``psi``, ``A`` and ``B`` through the Ackermann fold of
:meth:`~koopman_place.policies.KoopmanPolicy.layers`.

Derivatives of the clipping (``fmin``/``fmax``) are those of a clamp; the
ReLU's derivative at 0 is 0, as in torch. With
``clamp_gradient="straight-through"`` the adjoint treats the state clamp
after each step as the identity (the forward pass is unchanged): a run
held at a state bound then still carries the derivative of the step that
pushed it there.
"""

import ctypes
import weakref

import casadi as ca
import numpy as np
import torch

from . import _compiled
from .nn import mlp_casadi
from .simulator import DRIVER_MEMORY, fast_simulator

__all__ = [
    "AdjointSimulator",
    "CLAMP_GRADIENTS",
    "ClosedLoopFunction",
    "adjoint_simulator",
    "closed_loop_torch",
    "flatten_layers_torch",
]

#: Derivatives of the state clamp the adjoint can use (see :class:`AdjointSimulator`).
CLAMP_GRADIENTS = ("exact", "straight-through", "straight-through-all")

_DRIVER = r"""
#include <stdlib.h>
#include <string.h>

""" + DRIVER_MEMORY + r"""

/* Adjoint of kp_closed_loop (eu = 0). X (N, T, n) saved states; ey (N, T, D) or NULL;
   theta (P, n_theta); pidx (N,); gY (N, T, D); gU (N, T-1, J) or NULL.
   Adds d/dtheta into gtheta (P, n_theta); writes d/dx0 into gx0 (N, n). */
int kp_closed_loop_adjoint(casadi_int N, casadi_int T, const casadi_real* X, const casadi_real* ey,
                           const casadi_real* theta, const casadi_int* pidx,
                           const casadi_real* gY, const casadi_real* gU,
                           casadi_real* gtheta, casadi_real* gx0) {
  kp_mem m; kp_work_fun works[2] = {cl_vjp_work, meas_vjp_work};
  if (kp_alloc(&m, works, 2)) return -1;
  casadi_real lam[KP_NX], lam_new[KP_NX], gth[KP_NTHETA];
  int flag = 0;
  for (casadi_int r = 0; r < N && !flag; ++r) {
    const casadi_real* th = theta + pidx[r] * KP_NTHETA;
    casadi_real* G = gtheta + pidx[r] * KP_NTHETA;
    const casadi_real* Xr = X + r * T * KP_NX;
    m.arg[0] = Xr + (T - 1) * KP_NX;
    m.arg[1] = ey ? ey + (r * T + T - 1) * KP_NY : kp_zeros;
    m.arg[2] = gY + (r * T + T - 1) * KP_NY;
    m.res[0] = lam;
    flag = meas_vjp(m.arg, m.res, m.iw, m.w, 0);
    for (casadi_int t = T - 2; t >= 0 && !flag; --t) {
      m.arg[0] = Xr + t * KP_NX;
      m.arg[1] = ey ? ey + (r * T + t) * KP_NY : kp_zeros;
      m.arg[2] = th;
      m.arg[3] = lam;
      m.arg[4] = gY + (r * T + t) * KP_NY;
      m.arg[5] = gU ? gU + (r * (T - 1) + t) * KP_NU : kp_zeros;
      m.res[0] = lam_new;
      m.res[1] = gth;
      flag = cl_vjp(m.arg, m.res, m.iw, m.w, 0);
      for (casadi_int k = 0; k < KP_NTHETA; ++k) G[k] += gth[k];
      memcpy(lam, lam_new, KP_NX * sizeof(casadi_real));
    }
    memcpy(gx0 + r * KP_NX, lam, KP_NX * sizeof(casadi_real));
  }
  kp_free(&m);
  return flag;
}
"""


def flatten_layers_torch(layers):
    """Differentiable :func:`koopman_place.nn.flatten_layers`: ``(P, n_theta)`` float64 tensor.

    Parameters
    ----------
    layers : list of (W, b)
        ``W (P, out, in)``, ``b (P, out)``.

    Returns
    -------
    torch.Tensor, shape (P, n_theta)
        Row-major ``W`` then ``b`` per layer, the layout of
        :func:`koopman_place.nn.mlp_casadi`; carries the layers' graph.

    Examples
    --------
    >>> from koopman_place.nn import mlp_init, flatten_layers
    >>> layers = mlp_init((2, 8, 1), seeds=[0, 1])
    >>> bool((flatten_layers_torch(layers).detach().numpy() == flatten_layers(layers)).all())
    True
    """
    parts = []
    for W, b in layers:
        parts.append(W.reshape(W.shape[0], -1))
        parts.append(b)
    return torch.cat(parts, dim=1).to(torch.float64)


_DRIVER_LANES = r"""
/* kp_closed_loop_adjoint, KP_LANES runs at a time (cl_vjp_lanes); the last group is padded with
   copies of its first run, whose results are dropped. Each run's parameter gradient is summed over
   time in its lane, then added to its policy's (the one-run driver adds step by step: the two
   agree to rounding). */
int kp_closed_loop_adjoint_lanes(casadi_int N, casadi_int T, const casadi_real* X,
                                 const casadi_real* ey, const casadi_real* theta,
                                 const casadi_int* pidx, const casadi_real* gY,
                                 const casadi_real* gU, casadi_real* gtheta, casadi_real* gx0) {
  enum { L = KP_LANES };
  kp_mem m; kp_work_fun works[1] = {meas_vjp_work};
  if (kp_alloc(&m, works, 1)) return -1;
  casadi_real xin[KP_NX * L], eyin[KP_NY * L], gyin[KP_NY * L], guin[KP_NU * L];
  casadi_real lam_a[KP_NX * L], lam_b[KP_NX * L], lam1[KP_NX];
  casadi_real* buf = (casadi_real*) malloc(sizeof(casadi_real) * 3 * KP_NTHETA * L);
  if (!buf) { kp_free(&m); return -1; }
  casadi_real* thin = buf;
  casadi_real* gth = buf + KP_NTHETA * L;
  casadi_real* acc = buf + 2 * KP_NTHETA * L;
  const casadi_real* in[6] = {xin, eyin, thin, lam_a, gyin, guin};
  casadi_real* res[2 * L];
  int flag = 0;
  if (!ey) for (int j = 0; j < KP_NY * L; ++j) eyin[j] = 0;
  if (!gU) for (int j = 0; j < KP_NU * L; ++j) guin[j] = 0;
  for (casadi_int g = 0; g < N && !flag; g += L) {
    int n_real = (int) (N - g < L ? N - g : L);
    for (int l = 0; l < L && !flag; ++l) {
      casadi_int r = g + (l < n_real ? l : 0);
      const casadi_real* th = theta + pidx[r] * KP_NTHETA;
      for (int j = 0; j < KP_NTHETA; ++j) { thin[j * L + l] = th[j]; acc[j * L + l] = 0; }
      m.arg[0] = X + (r * T + T - 1) * KP_NX;
      m.arg[1] = ey ? ey + (r * T + T - 1) * KP_NY : kp_zeros;
      m.arg[2] = gY + (r * T + T - 1) * KP_NY;
      m.res[0] = lam1;
      flag = meas_vjp(m.arg, m.res, m.iw, m.w, 0);
      for (int j = 0; j < KP_NX; ++j) lam_a[j * L + l] = lam1[j];
    }
    casadi_real* lam = lam_a;
    casadi_real* lam_new = lam_b;
    for (casadi_int t = T - 2; t >= 0 && !flag; --t) {
      for (int l = 0; l < L; ++l) {
        casadi_int r = g + (l < n_real ? l : 0);
        const casadi_real* xt = X + (r * T + t) * KP_NX;
        for (int j = 0; j < KP_NX; ++j) xin[j * L + l] = xt[j];
        if (ey) { const casadi_real* e = ey + (r * T + t) * KP_NY;
                  for (int j = 0; j < KP_NY; ++j) eyin[j * L + l] = e[j]; }
        const casadi_real* gy = gY + (r * T + t) * KP_NY;
        for (int j = 0; j < KP_NY; ++j) gyin[j * L + l] = gy[j];
        if (gU) { const casadi_real* gu = gU + (r * (T - 1) + t) * KP_NU;
                  for (int j = 0; j < KP_NU; ++j) guin[j * L + l] = gu[j]; }
      }
      in[3] = lam;
      res[0] = lam_new;
      res[L] = gth;
      cl_vjp_lanes(in, res);
      for (int j = 0; j < KP_NTHETA * L; ++j) acc[j] += gth[j];
      casadi_real* sw = lam; lam = lam_new; lam_new = sw;
    }
    for (int l = 0; l < n_real; ++l) {
      casadi_int r = g + l;
      casadi_real* G = gtheta + pidx[r] * KP_NTHETA;
      for (int j = 0; j < KP_NTHETA; ++j) G[j] += acc[j * L + l];
      for (int j = 0; j < KP_NX; ++j) gx0[r * KP_NX + j] = lam[j * L + l];
    }
  }
  free(buf);
  kp_free(&m);
  return flag;
}
"""


def _relu_if_else(h):
    return ca.vertcat(*[ca.if_else(h[i] > 0, h[i], 0) for i in range(h.size1())])


class AdjointSimulator:
    """Compiled closed-loop rollout with its adjoint (reverse-mode) pass.

    Parameters
    ----------
    plant : systems.ControlSystem
    layer_sizes : sequence of int
        Widths ``(D, hidden..., J)`` of the ReLU policy in the loop.
    substeps : int, optional
        RK4 steps per sample time; ``plant.rk4_substeps`` by default.
    clamp_gradient : {"exact", "straight-through", "straight-through-all"}
        Derivative of the state clamp after each step in the backward pass:
        that of the clamp (default; zero across a saturated state) or the
        identity, a surrogate gradient; "straight-through-all" treats the
        input clip as the identity as well (the step's derivative is taken
        at the clipped input). The forward pass is the same.
    lanes : int, optional
        Runs the compiled adjoint advances together
        (:data:`koopman_place.simulator.LANES` by default; 1: one at a time).
        Each run's gradient is then summed in its lane before it is added
        to its policy's, which agrees with one run at a time to rounding.

    Notes
    -----
    The forward pass is :meth:`FastSimulator.closed_loop
    <koopman_place.simulator.FastSimulator.closed_loop>` with ``eu = 0``
    (the same numbers). The backward pass uses a CasADi-generated
    vector-Jacobian product of the closed-loop step
    ``(x_t, theta) -> (x_{t+1}, y_t, u_t)``, compiled with a driver that
    loops backwards over time for all runs; without a C compiler the same
    functions run on CasADi's virtual machine (``backend == "casadi-vm"``).

    Examples
    --------
    >>> import numpy as np, systems
    >>> from koopman_place.nn import mlp_init, flatten_layers
    >>> plant = systems.vanderpol()
    >>> sim = AdjointSimulator(plant, (2, 4, 1))
    >>> theta = flatten_layers(mlp_init((2, 4, 1), seeds=[0]))
    >>> Y, U, X = sim.forward(np.array([[1.0, 0.0]]), theta, 20)
    >>> gtheta, gx0 = sim.backward(X, theta, np.ones_like(Y))
    >>> gtheta.shape, gx0.shape
    ((1, 17), (1, 2))
    """

    def __init__(self, plant, layer_sizes, substeps=None, lanes=None, clamp_gradient="exact"):
        if clamp_gradient not in CLAMP_GRADIENTS:
            raise ValueError(f"clamp_gradient must be one of {CLAMP_GRADIENTS}, "
                             f"got {clamp_gradient!r}")
        self.clamp_gradient = clamp_gradient
        self.fast = fast_simulator(plant, layer_sizes, substeps)
        self.plant = plant
        self.layer_sizes = self.fast.layer_sizes
        self.substeps = self.fast.substeps
        self.n_theta = self.fast.n_theta
        n, D, J = plant.n_states, plant.n_outputs, plant.n_inputs
        x = ca.SX.sym("x", n)
        ey = ca.SX.sym("ey", D)
        theta = ca.SX.sym("theta", self.n_theta)
        bx = ca.SX.sym("bx", n)
        by = ca.SX.sym("by", D)
        bu = ca.SX.sym("bu", J)
        y = plant.output_function()(x) + ey
        u = mlp_casadi(theta, self.layer_sizes, y, relu=_relu_if_else)
        clip_states = clamp_gradient == "exact"
        if clamp_gradient == "straight-through-all":
            # The step's derivative is taken at the clipped input, then passed to the policy
            # output as if the input clip were the identity.
            uc = ca.SX.sym("uc", J)
            w = ca.SX.sym("w", J)
            x_next = plant.rk4_expression(x, uc, self.substeps, clip_states=False,
                                          clip_inputs=False)
            gx_step, g_uc = ca.vertsplit(ca.gradient(ca.dot(bx, x_next), ca.vertcat(x, uc)),
                                         [0, n, n + J])
            rest = ca.gradient(ca.dot(by, y) + ca.dot(bu + w, u), ca.vertcat(x, theta))
            g = rest + ca.vertcat(gx_step, ca.SX.zeros(self.n_theta))
            u_clip = plant._clip_symbolic(u, *plant.input_bounds)
            g = ca.substitute(g, w, g_uc)
            g = ca.substitute(g, uc, u_clip)
        else:
            x_next = plant.rk4_expression(x, u, self.substeps, clip_states=clip_states)
            out = ca.dot(bx, x_next) + ca.dot(by, y) + ca.dot(bu, u)
            g = ca.gradient(out, ca.vertcat(x, theta))
        cl_vjp = ca.Function("cl_vjp", [x, ey, theta, bx, by, bu], [g[:n], g[n:]])
        meas_vjp = ca.Function("meas_vjp", [x, ey, by], [ca.gradient(ca.dot(by, y), x)])
        self._functions = {"cl_vjp": cl_vjp, "meas_vjp": meas_vjp}
        defines = (f"#define KP_NX {n}\n#define KP_NY {D}\n#define KP_NU {J}\n"
                   f"#define KP_NTHETA {self.n_theta}\n#define KP_MAXDIM {max(n, D, J)}\n")
        driver = defines + _DRIVER
        self.lanes = 1
        if lanes is None:
            from .simulator import LANES as lanes
        if int(lanes) > 1:
            lane_code = _compiled.lane_source(cl_vjp, lanes, "cl_vjp_lanes",
                                              lane_major_outputs=(0, 1))
            if lane_code is not None:
                self.lanes = int(lanes)
                driver += (f"#define KP_LANES {self.lanes}\n" + _compiled.lane_helpers(self.lanes)
                           + lane_code + _DRIVER_LANES)
        self._lib = _compiled.build_library([cl_vjp, meas_vjp], driver)
        self.backend = "compiled" if self._lib is not None else "casadi-vm"
        self._maps = {}

    def __repr__(self):
        return (f"AdjointSimulator(plant={self.plant.name!r}, layer_sizes={self.layer_sizes}, "
                f"substeps={self.substeps}, clamp_gradient={self.clamp_gradient!r}, "
                f"backend={self.backend!r})")

    def forward(self, x0, theta, T, policy_index=None, ey=None):
        """Closed-loop runs ``Y (N, T, D)``, ``U (N, T-1, J)``, ``X (N, T, n)``; see FastSimulator."""
        return self.fast.closed_loop(x0, theta, T, policy_index, ey)

    def backward(self, X, theta, gY, gU=None, policy_index=None, ey=None):
        """Vector-Jacobian product of :meth:`forward` at the saved states `X`.

        Parameters
        ----------
        X : numpy.ndarray, shape (N, T, n)
            States from :meth:`forward`.
        theta : numpy.ndarray, shape (P, n_theta)
        gY : numpy.ndarray, shape (N, T, D)
            Cotangent of ``Y``.
        gU : numpy.ndarray, shape (N, T-1, J), optional
            Cotangent of ``U`` (zero if omitted).
        policy_index : numpy.ndarray of int64, shape (N,), optional
        ey : numpy.ndarray, shape (N, T, D), optional
            The measurement noise of the forward pass.

        Returns
        -------
        gtheta : numpy.ndarray, shape (P, n_theta)
            Summed over each policy's runs.
        gx0 : numpy.ndarray, shape (N, n)
        """
        p = self.plant
        n, D, J = p.n_states, p.n_outputs, p.n_inputs
        X = np.ascontiguousarray(X, dtype=np.float64)
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        N, T = X.shape[:2]
        if theta.ndim != 2 or theta.shape[1] != self.n_theta:
            raise ValueError(f"theta must have shape (P, {self.n_theta}), got {theta.shape}")
        pidx = (np.zeros(N, dtype=np.int64) if policy_index is None
                else np.ascontiguousarray(policy_index, dtype=np.int64))
        if pidx.shape != (N,) or (N and (pidx.min() < 0 or pidx.max() >= theta.shape[0])):
            raise ValueError(f"policy_index must have shape ({N},) with values in "
                             f"[0, {theta.shape[0]})")
        gY = np.ascontiguousarray(gY, dtype=np.float64)
        gU = None if gU is None else np.ascontiguousarray(gU, dtype=np.float64)
        ey = None if ey is None else np.ascontiguousarray(ey, dtype=np.float64)
        gtheta = np.zeros(theta.shape)
        gx0 = np.empty((N, n))
        if self._lib is None:
            return self._backward_vm(X, theta, gY, gU, pidx, ey, gtheta, gx0)
        c = _compiled.as_c
        driver = (self._lib.kp_closed_loop_adjoint_lanes if self.lanes > 1
                  else self._lib.kp_closed_loop_adjoint)
        flag = driver(
            ctypes.c_longlong(N), ctypes.c_longlong(T), c(X, (N, T, n), "X"),
            None if ey is None else c(ey, (N, T, D), "ey"), c(theta, theta.shape, "theta"),
            c(pidx, (N,), "policy_index", np.int64), c(gY, (N, T, D), "gY"),
            None if gU is None else c(gU, (N, T - 1, J), "gU"),
            c(gtheta, gtheta.shape, "gtheta"), c(gx0, gx0.shape, "gx0"))
        if flag != 0:
            raise RuntimeError(f"compiled adjoint failed with status {flag}")
        return gtheta, gx0

    def _mapped(self, name, n):
        key = (name, n)
        if key not in self._maps:
            self._maps[key] = self._functions[name].map(n)
        return self._maps[key]

    def _backward_vm(self, X, theta, gY, gU, pidx, ey, gtheta, gx0):
        N, T = X.shape[:2]
        D, J = self.plant.n_outputs, self.plant.n_inputs
        ey = np.zeros((N, T, D)) if ey is None else ey
        gU = np.zeros((N, T - 1, J)) if gU is None else gU
        th = theta[pidx].T
        lam = np.asarray(self._mapped("meas_vjp", N)(X[:, T - 1].T, ey[:, T - 1].T,
                                                     gY[:, T - 1].T))
        f = self._mapped("cl_vjp", N)
        gth_runs = np.zeros((N, self.n_theta))
        for t in range(T - 2, -1, -1):
            lam, gth = f(X[:, t].T, ey[:, t].T, th, lam, gY[:, t].T, gU[:, t].T)
            lam = np.asarray(lam)
            gth_runs += np.asarray(gth).T
        np.add.at(gtheta, pidx, gth_runs)
        gx0[:] = lam.T
        return gtheta, gx0


_CACHE = weakref.WeakKeyDictionary()


def adjoint_simulator(plant, layer_sizes, substeps=None, clamp_gradient="exact"):
    """A cached :class:`AdjointSimulator` for `plant` (one per layer layout, substeps and clamp gradient)."""
    per_plant = _CACHE.setdefault(plant, {})
    key = (tuple(int(s) for s in layer_sizes), substeps, clamp_gradient)
    if key not in per_plant:
        per_plant[key] = AdjointSimulator(plant, layer_sizes, substeps,
                                          clamp_gradient=clamp_gradient)
    return per_plant[key]


class ClosedLoopFunction(torch.autograd.Function):
    """``theta (P, n_theta) -> (Y (N, T, D), U (N, T-1, J))`` of the compiled closed loop.

    Use through :func:`closed_loop_torch`. The initial states and the
    measurement noise are constants; the gradient w.r.t. `theta` is the
    adjoint of :class:`AdjointSimulator`.
    """

    @staticmethod
    def forward(ctx, theta, sim, x0, T, policy_index, ey):
        """Compiled closed-loop runs for policy parameters `theta`; returns ``Y``, ``U`` tensors."""
        th = np.ascontiguousarray(theta.detach().cpu().numpy(), dtype=np.float64)
        Y, U, X = sim.forward(x0, th, T, policy_index, ey)
        ctx.sim, ctx.saved = sim, (X, th, policy_index, ey)
        ctx.theta_meta = (theta.dtype, theta.device)
        return torch.from_numpy(Y), torch.from_numpy(U)

    @staticmethod
    def backward(ctx, gY, gU):
        """The adjoint of :meth:`forward`: the gradient with respect to `theta` only."""
        X, th, pidx, ey = ctx.saved
        N, T = X.shape[:2]
        gY = (np.zeros((N, T, ctx.sim.plant.n_outputs)) if gY is None
              else gY.detach().cpu().numpy())
        gU = None if gU is None else gU.detach().cpu().numpy()
        gtheta, _ = ctx.sim.backward(X, th, gY, gU, pidx, ey)
        dtype, device = ctx.theta_meta
        return torch.from_numpy(gtheta).to(dtype=dtype, device=device), None, None, None, None, None


def closed_loop_torch(plant, theta, x0, T, policy_index=None, ey=None, layer_sizes=None,
                      clamp_gradient="exact"):
    """Differentiable closed-loop runs of flattened MLP policies.

    Parameters
    ----------
    plant : systems.ControlSystem
    theta : torch.Tensor, shape (P, n_theta)
        Flattened policy parameters, e.g. ``flatten_layers_torch(policy.layers()[0])``.
    x0 : numpy.ndarray, shape (N, n)
    T : int
    policy_index : numpy.ndarray of int, shape (N,), optional
    ey : numpy.ndarray, shape (N, T, D), optional
    layer_sizes : sequence of int
        Widths ``(D, ..., J)`` of the policy.
    clamp_gradient : {"exact", "straight-through", "straight-through-all"}
        See :class:`AdjointSimulator`.

    Returns
    -------
    Y : torch.Tensor, shape (N, T, D)
    U : torch.Tensor, shape (N, T-1, J)
        Policy outputs before clipping.

    Examples
    --------
    >>> import numpy as np, systems, torch
    >>> from koopman_place.nn import mlp_init
    >>> layers = mlp_init((2, 4, 1), seeds=[0])
    >>> theta = flatten_layers_torch(layers)
    >>> Y, U = closed_loop_torch(systems.vanderpol(), theta, np.array([[1.0, 0.0]]), 20,
    ...                          layer_sizes=(2, 4, 1))
    >>> Y.sum().backward()
    >>> layers[0][0].grad.shape
    torch.Size([1, 4, 2])
    """
    if layer_sizes is None:
        raise TypeError("layer_sizes is required, e.g. policy.layer_sizes")
    sim = adjoint_simulator(plant, layer_sizes, clamp_gradient=clamp_gradient)
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    N = x0.shape[0]
    pidx = (np.zeros(N, dtype=np.int64) if policy_index is None
            else np.ascontiguousarray(policy_index, dtype=np.int64))
    ey = None if ey is None else np.ascontiguousarray(ey, dtype=np.float64)
    return ClosedLoopFunction.apply(theta, sim, x0, int(T), pidx, ey)
