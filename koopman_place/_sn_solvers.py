"""Solvers of the Koopman-autoencoder (SN) fit: the loss, its hand-written gradient, Adam, BFGS.

Private to :mod:`koopman_place.identification`, which validates the data and the
configuration and calls one of these on the standardised windows.
"""

import math
import types
import numpy as np
import torch
from .nn import mlp_forward
from .optim import BatchedAdam, select_policies
from ._sn_kernel import CompiledSNEpoch, CompiledSNValue, sn_kernel


def _windows(Y, U, L):
    """Windows of L+1 measurements and L controls: ``(P, M, L+1, D)``, ``(P, M, L, J)``."""
    P, N, T, D = Y.shape
    y = Y.unfold(2, L + 1, 1)                # (P, N, T-L, D, L+1)
    u = U.unfold(2, L, 1)[:, :, :T - L]       # (P, N, T-L, J, L)
    y = y.permute(0, 1, 2, 4, 3).reshape(P, N * (T - L), L + 1, D)
    u = u.permute(0, 1, 2, 4, 3).reshape(P, N * (T - L), L, U.shape[-1])
    return y, u


def _losses(psi, dec, A, B, y, u, weights):
    """Per-model loss ``(P,)`` on windows ``y (P, M, L+1, D)``, ``u (P, M, L, J)``."""
    P, M, L1, D = y.shape
    g = mlp_forward(psi, y.reshape(P, M * L1, D)).reshape(P, M, L1, -1)
    Bu = u @ B.transpose(1, 2).unsqueeze(1)                 # (P, M, L, K)
    gh = g[:, :, 0]
    preds = []
    for step in range(L1 - 1):
        gh = gh @ A.transpose(1, 2) + Bu[:, :, step]
        preds.append(gh)
    gh = torch.stack(preds, dim=2)                          # (P, M, L, K)
    # One decoder pass for the reconstructions and the predictions.
    both = mlp_forward(dec, torch.cat([g, gh], dim=2).reshape(P, M * (2 * L1 - 1), -1))
    both = both.reshape(P, M, 2 * L1 - 1, D)
    loss_rec = ((both[:, :, :L1] - y) ** 2).mean((1, 2, 3))
    loss_pred = ((both[:, :, L1:] - y[:, :, 1:]) ** 2).mean((1, 2, 3))
    loss_lat = ((gh - g[:, :, 1:]) ** 2).mean((1, 2, 3))
    w = weights
    return w[0] * loss_rec + w[1] * loss_lat + w[2] * loss_pred


def _theta_layout(D, K, J, H):
    """Shapes of the blocks of the flat parameter vector of the hand-written SN gradient.

    Every affine map carries its bias as a last column (``[W | b]``), so one
    matrix product gives both; the latent model is ``[A | 0 | B]`` acting on
    ``[g, 1, u]``: its middle column meets the constant of the decoder input,
    and its gradient is set to zero, so Adam keeps it at zero.
    """
    return [(H, D + 1), (K, H + 1), (H, K + 1), (D, H + 1), (K, K + 1 + J)]


def _theta_views(theta, D, K, J, H):
    out, o = [], 0
    for r, c in _theta_layout(D, K, J, H):
        out.append(theta[..., o:o + r * c].reshape(theta.shape[:-1] + (r, c)))
        o += r * c
    return out


def _to_theta(params, D, K, J, H):
    """Torch parameters ``(W1, b1, W2, b2, V1, c1, V2, c2, A, B)`` (leading P) -> ``theta (P, n)``."""
    P = params[0].shape[0]
    theta = np.zeros((P, sum(r * c for r, c in _theta_layout(D, K, J, H))))
    arrays = [p.detach().numpy() for p in params]
    views = _theta_views(theta, D, K, J, H)
    for view, W, b in zip(views[:4], arrays[0:8:2], arrays[1:8:2]):
        view[..., :-1] = W
        view[..., -1] = b
    views[4][..., :K] = arrays[8]
    views[4][..., K + 1:] = arrays[9]
    return theta


def _from_theta(theta, D, K, J, H):
    """The inverse of :func:`_to_theta`: a list of torch tensors with leading P."""
    views = _theta_views(theta, D, K, J, H)
    out = []
    for view in views[:4]:
        out += [view[..., :-1], view[..., -1]]
    out += [views[4][..., :K], views[4][..., K + 1:]]
    return [torch.from_numpy(np.ascontiguousarray(a)) for a in out]


def _window_arrays(Y, U, L):
    """Windows of one fit's sequences ``Y (N, T, D)``, ``U (N, T-1, J)`` for :class:`_SNGradient`.

    Returns ``X (N*(T-L), L+1, D+1)``, the samples of each window in the order
    ``y_1 .. y_L, y_0`` with a column of ones, and ``Uw (N*(T-L), L, J)``;
    window ``n*(T-L) + t`` starts at sample ``t`` of sequence ``n``, as in :func:`_windows`.
    """
    N, T, D = Y.shape
    W = T - L
    idx = np.arange(W)[:, None] + np.array(list(range(1, L + 1)) + [0])
    X = np.ones((N, W, L + 1, D + 1))
    X[..., :D] = Y[:, idx]
    Uw = U[:, np.arange(W)[:, None] + np.arange(L)]
    return X.reshape(N * W, L + 1, D + 1), Uw.reshape(N * W, L, U.shape[-1])


def _point_major(X, Uw):
    """Windows ``(S, M, L+1, D+1)``, ``(S, M, L, J)`` -> ``(S, (L+1) M, D+1)``, ``(S, L, M, J)``."""
    S, M, L1, D1 = X.shape
    return (np.ascontiguousarray(X.transpose(0, 2, 1, 3)).reshape(S, L1 * M, D1),
            np.ascontiguousarray(Uw.transpose(0, 2, 1, 3)))


class _SNGradient:
    """The SN loss of :func:`_losses` and its gradient on `M` windows, written out by hand.

    One fit, float64, every buffer preallocated: a minibatch step is a fixed
    sequence of about forty numpy and torch calls on the same memory, on
    arrays of a few thousand numbers, without the graph bookkeeping of
    autograd, which dominates at these sizes. The parameters are read from, and the
    gradient written to, views of the flat vectors `theta` and `grad`
    (layout :func:`_theta_layout`), so Adam updates them in place.

    The points of a window are kept point-major in one latent buffer ``Z``
    of ``2L + 1`` rows of ``M`` windows: ``g(y_1) .. g(y_L), g(y_0)``, then
    the predictions ``ghat_1 .. ghat_L``; its columns are ``[g, 1, u]``, so
    the decoder reads ``[g, 1]`` and each prediction step reads the row
    before it whole.
    """

    def __init__(self, M, D, K, J, H, L, weights, theta, grad=None):
        self.M, self.D, self.L = M, D, L
        L1, n = L + 1, 2 * L + 1
        C = K + 1 + J
        views = _theta_views(theta[0], D, K, J, H)
        self.W1aT, self.W2aT, self.V1aT, self.V2aT, self.ABT = [v.T for v in views]
        self.W2a, self.V2a = views[1], views[3]
        self.V1, self.A = views[2][:, :K], views[4][:, :K]
        # Buffers with a constant column of ones: ReLU keeps it at one.
        self.H1 = np.zeros((L1 * M, H + 1))
        self.H1[:, H] = 1.0
        self.Q1 = np.zeros((n * M, H + 1))
        self.Q1[:, H] = 1.0
        self.Z = np.zeros((n, M, C))
        self.Z[..., K] = 1.0
        self.H1h, self.Q1h = self.H1[:, :H], self.Q1[:, :H]
        Zf = self.Z.reshape(n * M, C)
        self.Zd, self.Genc = Zf[:, :K + 1], Zf[:L1 * M, :K]
        self.Zu = self.Z[L:n - 1, :, K + 1:]
        self.roll = [(self.Z[L + l], self.Z[L1 + l, :, :K]) for l in range(L)]
        self.lat_a, self.lat_b = self.Z[L1:, :, :K], self.Z[:L, :, :K]
        self.Out = np.zeros((n * M, D))
        self.E3 = self.Out.reshape(n, M, D)
        self.E_rec, self.E_pred = self.E3[:L1], self.E3[L1:]
        self.dOut = np.zeros((n * M, D))
        self.dOut3 = self.dOut.reshape(n, M, D)
        self.Elat = np.zeros((L, M, K))
        self.dlat = np.zeros((L, M, K))
        w0, w1, w2 = weights
        # Twice the weight of each squared error: the gradient is E * cw, the loss (E . E cw) / 2.
        self.cw = np.empty((n, 1, 1))
        self.cw[:L1] = 2 * w0 / (M * L1 * D)
        self.cw[L1:] = 2 * w2 / (M * L * D)
        self.clat = 2 * w1 / (M * L * K)
        self.has_grad = grad is not None
        if grad is None:
            self._torch_views()
            return
        g = _theta_views(grad[0], D, K, J, H)
        self.gW1a, self.gW2a, self.gV1a, self.gV2a, self.gAB = g
        self.gAB_zero = self.gAB[:, K]
        self.dZ = np.zeros((n * M, K))
        dZ3 = self.dZ.reshape(n, M, K)
        self.dGT, self.dGHT = self.dZ[:L1 * M].T, self.dZ[L1 * M:].T
        self.dG = self.dZ[:L1 * M]
        self.Zin = Zf[L * M:(n - 1) * M]
        self.dQ = np.zeros((n * M, H + 1))
        self.dQhT, self.dQh = self.dQ[:, :H].T, self.dQ[:, :H]
        self.dH = np.zeros((L1 * M, H + 1))
        self.dHhT = self.dH[:, :H].T
        self.dOutT = self.dOut.T
        self.back = [(dZ3[L + l], dZ3[L1 + l]) for l in reversed(range(L))]
        self.dlat_a, self.dlat_b = dZ3[L1:], dZ3[:L]
        self.tmp = np.zeros((M, K))

        self._torch_views()

    def _torch_views(self):
        # The large matrix products, ReLUs and masks run in torch, on the same memory:
        # for these shapes torch's kernels are cheaper than numpy's; the small
        # and strided operations stay in numpy, where a call costs less.
        tv = _torch_view
        self.t = types.SimpleNamespace(**{name: tv(getattr(self, name)) for name in (
            "W1aT", "W2aT", "V1aT", "V2aT", "W2a", "V2a", "V1", "H1", "Q1", "H1h", "Q1h", "Zd", "Genc",
            "Out", "dOut", "dOut3", "E3", "cw")})
        if self.has_grad:
            for name in ("dOutT", "gV2a", "dQ", "dQh", "dQhT", "gV1a", "dZ", "dGT", "gW2a", "dG", "dH",
                         "gW1a", "dHhT"):
                setattr(self.t, name, tv(getattr(self, name)))

    def __call__(self, X, U, Xt, grad=True):
        """The loss (float) on windows ``X ((L+1) M, D+1)``, ``U (L, M, J)`` (:func:`_point_major`).

        `Xt` is `X` as a torch tensor (the same memory). With `grad`, the
        gradient is written into the `grad` vector given at construction.
        """
        mm, t, L1, D = torch.mm, self.t, self.L + 1, self.D
        mm(Xt, t.W1aT, out=t.H1h)
        np.maximum(self.H1, 0.0, out=self.H1)
        mm(t.H1, t.W2aT, out=t.Genc)
        np.copyto(self.Zu, U)
        for src, dst in self.roll:
            np.matmul(src, self.ABT, out=dst)
        mm(t.Zd, t.V1aT, out=t.Q1h)
        t.Q1.clamp_min_(0.0)
        mm(t.Q1, t.V2aT, out=t.Out)
        X3 = X.reshape(L1, self.M, D + 1)
        np.subtract(self.E_rec, X3[..., :D], out=self.E_rec)
        np.subtract(self.E_pred, X3[:L1 - 1, :, :D], out=self.E_pred)
        torch.mul(t.E3, t.cw, out=t.dOut3)
        np.subtract(self.lat_a, self.lat_b, out=self.Elat)
        np.multiply(self.Elat, self.clat, out=self.dlat)
        loss = 0.5 * (float(np.vdot(self.Out, self.dOut)) + float(np.vdot(self.Elat, self.dlat)))
        if not grad:
            return loss
        # Decoder, then the latent errors, then back through the prediction steps, then the encoder.
        mm(t.dOutT, t.Q1, out=t.gV2a)
        mm(t.dOut, t.V2a, out=t.dQ)
        _relu_backward(t.dQ, t.Q1, 0.0, grad_input=t.dQ)
        mm(t.dQhT, t.Zd, out=t.gV1a)
        mm(t.dQh, t.V1, out=t.dZ)
        self.dlat_a += self.dlat
        self.dlat_b -= self.dlat
        tmp = self.tmp
        for dst, src in self.back:
            np.matmul(src, self.A, out=tmp)
            dst += tmp
        np.matmul(self.dGHT, self.Zin, out=self.gAB)
        self.gAB_zero[...] = 0.0
        mm(t.dGT, t.H1, out=t.gW2a)
        mm(t.dG, t.W2a, out=t.dH)
        _relu_backward(t.dH, t.H1, 0.0, grad_input=t.dH)
        mm(t.dHhT, Xt, out=t.gW1a)
        return loss


# grad_input = grad where the ReLU output is > 0, else 0: the mask and the product in one call.
_relu_backward = torch.ops.aten.threshold_backward.grad_input._op


def _torch_view(a):
    """A torch tensor on the memory of the numpy array (or view) `a`."""
    base = a
    while isinstance(base.base, np.ndarray):
        base = base.base
    offset = (a.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // a.itemsize
    return torch.as_strided(torch.from_numpy(base), a.shape, [s // a.itemsize for s in a.strides], offset)


class _SNSequenceLoss:
    """The SN loss of all windows of whole sequences (the held-out loss), by hand.

    Equal to :func:`_losses` on every window of the sequences (as
    :func:`_sequence_losses`): each sample is encoded and reconstructed once,
    its reconstruction error weighted by the number of windows holding it,
    so it costs about half of :class:`_SNGradient` on the windows.
    """

    def __init__(self, Y, U, L, weights, theta, D, K, J, H):
        N, T, _ = Y.shape
        W = T - L
        views = _theta_views(theta[0], D, K, J, H)
        self.W1aT, self.W2aT, self.V1aT, self.V2aT = [v.T for v in views[:4]]
        self.AT, self.BT = views[4][:, :K].T, views[4][:, K + 1:].T
        self.N, self.T, self.W, self.L, self.K = N, T, W, L, K
        self.Y, self.U = Y, U
        self.Ya = np.ones((N * T, D + 1))
        self.Ya[:, :D] = Y.reshape(N * T, D)
        self.H1 = np.ones((N * T, H + 1))
        self.Zr = np.ones((N * T, K + 1))
        self.G3 = self.Zr.reshape(N, T, K + 1)[..., :K]
        self.Q1r = np.ones((N * T, H + 1))
        self.R = np.zeros((N * T, D))
        self.Zp = np.ones((L, N, W, K + 1))
        self.Q1p = np.ones((L * N * W, H + 1))
        self.Rp = np.zeros((L * N * W, D))
        self.Yp = np.ascontiguousarray(np.stack([Y[:, l + 1:l + 1 + W] for l in range(L)]))
        t = np.arange(T)
        count = np.minimum(t, W - 1) - np.maximum(0, t - L) + 1
        w0, w1, w2 = weights
        self.c_rec = np.repeat((w0 * count / (N * W * (L + 1) * D))[None, :], N, 0).reshape(N * T, 1)
        self.c_lat, self.c_pred = w1 / (N * W * L * K), w2 / (N * W * L * D)

        self.G0 = np.zeros((N, W, K))
        self.Zp2 = [z.reshape(N * W, K + 1)[:, :K] for z in self.Zp]
        tv = _torch_view
        self.t = types.SimpleNamespace(**{name: tv(getattr(self, name)) for name in (
            "Ya", "W1aT", "W2aT", "V1aT", "V2aT", "H1", "Zr", "Q1r", "R", "Q1p", "Rp")})
        self.t.H1h, self.t.Zrk, self.t.Q1rh = tv(self.H1[:, :H]), tv(self.Zr[:, :K]), tv(self.Q1r[:, :H])
        self.t.Zpf, self.t.Q1ph = tv(self.Zp.reshape(-1, K + 1)), tv(self.Q1p[:, :H])

    def __call__(self):
        mm, t, K, W = torch.mm, self.t, self.K, self.W
        mm(t.Ya, t.W1aT, out=t.H1h)
        t.H1.clamp_min_(0.0)
        mm(t.H1, t.W2aT, out=t.Zrk)
        mm(t.Zr, t.V1aT, out=t.Q1rh)
        t.Q1r.clamp_min_(0.0)
        mm(t.Q1r, t.V2aT, out=t.R)
        self.R -= self.Ya[:, :-1]
        loss = float(np.vdot(self.R, self.R * self.c_rec))
        Bu = np.matmul(self.U, self.BT)
        lat = 0.0
        np.copyto(self.G0, self.G3[:, :W])
        prev = self.G0.reshape(-1, K)
        for l in range(self.L):
            gh = self.Zp2[l]
            np.matmul(prev, self.AT, out=gh)
            gh3 = self.Zp[l, ..., :K]
            gh3 += Bu[:, l:l + W]
            e = gh3 - self.G3[:, l + 1:l + 1 + W]
            lat += float(np.vdot(e, e))
            prev = gh
        mm(t.Zpf, t.V1aT, out=t.Q1ph)
        t.Q1p.clamp_min_(0.0)
        mm(t.Q1p, t.V2aT, out=t.Rp)
        e = self.Rp.reshape(self.Yp.shape) - self.Yp
        return loss + self.c_lat * lat + self.c_pred * float(np.vdot(e, e))


class _FlatAdam:
    """:class:`BatchedAdam` for one fit on a flat numpy vector, updated in place.

    The same formula in the same order of operations, so given the same
    gradients it gives the same parameters to the last bit. The bias
    corrections of the first `n_table` steps are formed at once, as
    BatchedAdam forms them (numpy array power: Python's float power can
    differ from it in the last bit).
    """

    def __init__(self, theta, lr, betas=(0.9, 0.999), eps=1e-8, n_table=0):
        self.theta, self.lr, (self.beta1, self.beta2), self.eps = theta, lr, betas, eps
        self.m = np.zeros_like(theta)
        self.v = np.zeros_like(theta)
        self.tmp = np.zeros_like(theta)
        self.den = np.zeros_like(theta)
        self.steps = 0
        self._c1, self._c2 = self._corrections(np.arange(1, n_table + 1, dtype=float))

    def _corrections(self, s):
        s = s[:, None]
        return (self.lr / (1 - self.beta1 ** s))[:, 0].tolist(), np.sqrt(1 - self.beta2 ** s)[:, 0].tolist()

    def step(self, g):
        self.steps += 1
        if self.steps <= len(self._c1):
            c1, c2 = self._c1[self.steps - 1], self._c2[self.steps - 1]
        else:
            (c1,), (c2,) = self._corrections(np.array([float(self.steps)]))
        m, v, tmp, den = self.m, self.v, self.tmp, self.den
        m *= self.beta1
        np.multiply(g, 1 - self.beta1, out=tmp)
        m += tmp
        v *= self.beta2
        np.multiply(g, g, out=tmp)
        tmp *= 1 - self.beta2
        v += tmp
        np.sqrt(v, out=den)
        den /= c2
        den += self.eps
        np.multiply(m, c1, out=tmp)
        tmp /= den
        self.theta -= tmp


def _train_adam(params, n_psi, data, seeds, config):
    """Minibatch Adam over windows, early stopping per epoch (``solver="adam"``).

    The algorithm of :func:`_train_adam_autograd` (same initialisation,
    minibatches, Adam and stopping rule) with the gradient of
    :class:`_SNGradient`. The fits run one after the other: each owns its
    shuffles and its stopping epoch, so a fit does not depend on its
    batch-mates, and a fit that has stopped costs nothing.
    """
    if n_psi != 2 or len(params) != 10:
        raise ValueError("solver='adam' supports one hidden layer in encoder and decoder; "
                         "use solver='adam-autograd'")
    P = len(seeds)
    H, D = params[0].shape[1:]
    K, J = params[9].shape[1:]
    Ytr, Utr = (t.numpy() for t in data["train"])
    Yva, Uva = (t.numpy() for t in data["validation"])
    theta0 = _to_theta(params, D, K, J, H)
    best = np.empty_like(theta0)
    best_val = np.full(P, np.inf)
    best_epoch = np.zeros(P, dtype=np.int64)
    hist_tr = np.full((P, config.max_epochs), np.nan)
    hist_va = np.full((P, config.max_epochs), np.nan)
    n_epochs = 0
    for p in range(P):
        out = _fit_one_adam(theta0[p:p + 1], Ytr[p], Utr[p], Yva[p], Uva[p], seeds[p], config, D, K, J, H)
        best[p], best_val[p], best_epoch[p], tr, va = out
        hist_tr[p, :len(tr)] = tr
        hist_va[p, :len(va)] = va
        n_epochs = max(n_epochs, len(tr))
    return (_from_theta(best, D, K, J, H), best_val, best_epoch,
            hist_tr[:, :n_epochs], hist_va[:, :n_epochs])


def _fit_one_adam(theta, Ytr, Utr, Yva, Uva, seed, config, D, K, J, H):
    L = config.horizon
    theta = theta.copy()
    grad = np.zeros_like(theta)
    n_windows = Ytr.shape[0] * (Ytr.shape[1] - L)
    batch = min(config.batch_size, n_windows)
    n_steps = max(1, n_windows // batch)
    opt = _FlatAdam(theta, config.resolved_lr, n_table=config.max_epochs * n_steps)
    best, best_val, best_epoch = theta[0].copy(), np.inf, 0
    hist_tr, hist_va = [], []
    shuffle = np.random.default_rng([seed, 13])
    lib = sn_kernel(D, K, J, H, L, config.weights) if config.kernel == "compiled" else None
    if lib is not None:
        # The same minibatches and Adam, one C call per epoch (decision D20), and the
        # held-out loss in one more.
        fast = CompiledSNEpoch(lib, Ytr, Utr, theta[0], opt._c1, opt._c2)
        f_va = CompiledSNValue(lib, Yva, Uva, theta[0], L)

        def run_epoch():
            return fast.epoch(shuffle.permutation(n_windows)[:n_steps * batch].reshape(n_steps, batch))
    else:
        f_va = _SNSequenceLoss(Yva, Uva, L, config.weights, theta, D, K, J, H)
        X_tr, U_tr = _window_arrays(Ytr, Utr, L)
        run_epoch = _numpy_epochs(theta, grad, opt, X_tr, U_tr, shuffle, batch, n_steps, config, D, K, J, H)
    for epoch in range(config.max_epochs):
        train_loss = run_epoch()
        val = f_va()
        hist_tr.append(train_loss / n_steps)
        hist_va.append(val)
        if val < best_val:
            best_val, best_epoch = val, epoch + 1
            best[:] = theta[0]
        if epoch + 1 - best_epoch >= config.patience:
            break
    return best, best_val, best_epoch, np.array(hist_tr), np.array(hist_va)


def _numpy_epochs(theta, grad, opt, X_tr, U_tr, shuffle, batch, n_steps, config, D, K, J, H):
    """An epoch of minibatch steps by :class:`_SNGradient` (``kernel="numpy"``); returns the loss sum."""
    L = config.horizon
    n_windows = X_tr.shape[0]
    f_tr = _SNGradient(batch, D, K, J, H, L, config.weights, theta, grad)
    gflat = grad[0]
    # Point-major rows, so that one `take` per epoch lays out every minibatch of
    # the epoch contiguously, in the order _SNGradient reads it.
    X_rows = np.ascontiguousarray(X_tr.transpose(1, 0, 2)).reshape(-1, D + 1)
    U_rows = np.ascontiguousarray(U_tr.transpose(1, 0, 2)).reshape(-1, J)
    x_off = (np.arange(L + 1) * n_windows)[None, :, None]
    u_off = (np.arange(L) * n_windows)[None, :, None]

    def run_epoch():
        order = shuffle.permutation(n_windows)[:n_steps * batch].reshape(n_steps, 1, batch)
        Xe = np.take(X_rows, (order + x_off).reshape(-1), axis=0).reshape(n_steps, (L + 1) * batch, D + 1)
        Ue = np.take(U_rows, (order + u_off).reshape(-1), axis=0).reshape(n_steps, L, batch, J)
        train_loss = 0.0
        for x, u, xt in zip(Xe, Ue, torch.from_numpy(Xe).unbind(0)):
            loss = f_tr(x, u, xt)
            # A step whose loss or gradient is not finite is skipped, as in BatchedAdam's mask.
            if math.isfinite(loss + np.add.reduce(gflat)):
                opt.step(grad)
            train_loss += loss
        return train_loss
    return run_epoch


def _train_adam_autograd(params, n_psi, data, seeds, config):
    """Minibatch Adam over windows, early stopping per epoch, torch autograd (``solver="adam-autograd"``)."""
    P = len(seeds)
    L = config.horizon
    ar = torch.arange(P)[:, None]
    y_tr, u_tr = _windows(*data["train"], L)
    y_va, u_va = _windows(*data["validation"], L)
    psi = [tuple(params[2 * i:2 * i + 2]) for i in range(n_psi)]
    dec = [tuple(params[2 * i:2 * i + 2]) for i in range(n_psi, (len(params) - 2) // 2)]
    A, Bm = params[-2:]

    opt = BatchedAdam(params, lr=config.resolved_lr)
    best = [p.detach().clone() for p in params]
    best_val = np.full(P, np.inf)
    best_epoch = np.zeros(P, dtype=np.int64)
    active = np.ones(P, dtype=bool)
    hist_tr = np.full((P, config.max_epochs), np.nan)
    hist_va = np.full((P, config.max_epochs), np.nan)
    weights = config.weights

    n_windows = y_tr.shape[1]
    batch = min(config.batch_size, n_windows)
    n_steps = max(1, n_windows // batch)
    shuffles = [np.random.default_rng([s, 13]) for s in seeds]
    for epoch in range(config.max_epochs):
        # Each fit shuffles its own windows, so a fit does not depend on its batch-mates.
        order = torch.from_numpy(np.stack([g.permutation(n_windows) for g in shuffles]))
        train_loss = torch.zeros(P, dtype=torch.float64)
        for step in range(n_steps):
            sel = order[:, step * batch:(step + 1) * batch]
            opt.zero_grad()
            loss = _losses(psi, dec, A, Bm, y_tr[ar, sel], u_tr[ar, sel], weights)
            loss.sum().backward()
            finite = torch.isfinite(loss)
            for p in params:
                finite &= torch.isfinite(p.grad.reshape(P, -1)).all(1)
            opt.step(finite & torch.from_numpy(active))
            train_loss += loss.detach()
        with torch.no_grad():
            val = _losses(psi, dec, A, Bm, y_va, u_va, weights).numpy()
        hist_tr[:, epoch] = train_loss.numpy() / n_steps
        hist_va[:, epoch] = val
        improved = active & (val < best_val)
        if improved.any():
            best_val[improved] = val[improved]
            best_epoch[improved] = epoch + 1
            m = torch.from_numpy(improved)
            with torch.no_grad():
                for b, p in zip(best, params):
                    b.copy_(select_policies(m, p, b))
        active &= (epoch + 1 - best_epoch) < config.patience
        if not active.any():
            break
    n = epoch + 1
    return best, best_val, best_epoch, hist_tr[:, :n], hist_va[:, :n]


def _per_sequence(layers, N):
    """Stacked layers ``(P, ...)`` repeated for each of `N` sequences: ``(P * N, ...)``."""
    return [(W.unsqueeze(1).expand(-1, N, -1, -1).reshape(-1, *W.shape[1:]),
             b.unsqueeze(1).expand(-1, N, -1).reshape(-1, b.shape[-1])) for W, b in layers]


def _sequence_losses(psi, dec, A, B, Y, U, L, weights):
    """Per-model loss ``(P,)`` of all windows of whole sequences ``Y (P, N, T, D)``, ``U (P, N, T-1, J)``.

    It equals :func:`_losses` on the windows of the sequences, with fewer
    operations and no window copies: every sample is encoded and
    reconstructed once (a sample lies in up to ``L + 1`` windows, so its
    reconstruction error is weighted by that count), and the prediction
    targets are strided views of the sequences.
    """
    P, N, T, D = Y.shape
    W = T - L
    t = np.arange(T)
    count = np.minimum(t, W - 1) - np.maximum(0, t - L) + 1        # windows holding sample t
    rec_weight = torch.from_numpy(count / (N * W * (L + 1) * D))
    # One small matrix product per sequence: batched GEMM whatever P is (so a fit does
    # not depend on its batch-mates) and several times faster than one tall product.
    psi, dec = _per_sequence(psi, N), _per_sequence(dec, N)
    g = mlp_forward(psi, Y.reshape(P * N, T, D))
    K = g.shape[-1]
    rec = mlp_forward(dec, g).reshape(P, N, T, D)
    g = g.reshape(P, N, T, K)
    loss_rec = (((rec - Y) ** 2).sum(-1) * rec_weight).sum((1, 2))
    Bu = U @ B.transpose(1, 2).unsqueeze(1)                            # (P, N, T-1, K)
    At = A.transpose(1, 2).unsqueeze(1)
    gh = g[:, :, :W]
    preds = []
    loss_lat = 0.0
    for step in range(L):
        gh = gh @ At + Bu[:, :, step:step + W]
        preds.append(gh)
        loss_lat = loss_lat + ((gh - g[:, :, step + 1:step + 1 + W]) ** 2).sum((1, 2, 3))
    loss_lat = loss_lat / (N * L * W * K)
    gh = torch.stack(preds, dim=2)                                      # (P, N, L, W, K)
    y_target = Y.unfold(2, W, 1)[:, :, 1:].transpose(-1, -2)           # a view (P, N, L, W, D)
    pred = mlp_forward(dec, gh.reshape(P * N, L * W, K)).reshape(P, N, L, W, D)
    loss_pred = ((pred - y_target) ** 2).mean((1, 2, 3, 4))
    w = weights
    return w[0] * loss_rec + w[1] * loss_lat + w[2] * loss_pred


class _SequenceLoss:
    """:func:`_sequence_losses` of fixed data over flat parameters ``theta (P, n)``."""

    def __init__(self, params, n_psi, Y, U, L, weights):
        self.shapes = [tuple(p.shape[1:]) for p in params]
        self.sizes = [int(np.prod(s)) for s in self.shapes]
        self.n_psi = n_psi
        self.Y, self.U, self.L, self.weights = Y, U, L, weights

    def split(self, theta):
        P = theta.shape[0]
        parts = [t.reshape((P,) + s) for t, s in zip(torch.split(theta, self.sizes, dim=1), self.shapes)]
        k = 2 * self.n_psi
        psi = list(zip(parts[0:k:2], parts[1:k:2]))
        dec = list(zip(parts[k:-2:2], parts[k + 1:-2:2]))
        return psi, dec, parts[-2], parts[-1]

    def __call__(self, theta):
        return _sequence_losses(*self.split(theta), self.Y, self.U, self.L, self.weights)

    def value_and_grad(self, theta):
        theta = theta.detach().requires_grad_(True)
        loss = self(theta)
        (grad,) = torch.autograd.grad(loss.sum(), theta)
        return loss.detach(), grad


def _rowdot(a, b):
    return (a * b).sum(-1)


def _train_bfgs(params, n_psi, data, seeds, config):
    """Full-batch BFGS, one inverse Hessian and line search per fit (``solver="bfgs"``).

    Every quantity is computed row by row, so a fit's iterates do not depend
    on its batch-mates; a fit that has stopped keeps its parameters.
    """
    P = len(seeds)
    L = config.horizon
    f_train = _SequenceLoss(params, n_psi, *data["train"], L, config.weights)
    f_val = _SequenceLoss(params, n_psi, *data["validation"], L, config.weights)
    theta = torch.cat([p.detach().reshape(P, -1) for p in params], dim=1)
    n = theta.shape[1]
    max_iter = config.max_epochs
    eye = torch.eye(n, dtype=theta.dtype).expand(P, n, n)
    n_pairs = torch.zeros(P, dtype=torch.long)
    col = lambda x: x.unsqueeze(-1)  # noqa: E731

    f, g = f_train.value_and_grad(theta)
    H = eye * torch.clamp(1.0 / g.abs().sum(1), max=1.0).view(P, 1, 1)
    with torch.no_grad():
        val = f_val(theta).numpy()
    best = theta.clone()
    best_val = np.where(np.isfinite(val), val, np.inf)
    best_it = np.zeros(P, dtype=np.int64)
    run_best = np.full((P, max_iter + 1), np.inf)
    run_best[:, 0] = best_val
    hist_tr = np.full((P, max_iter), np.nan)
    hist_va = np.full((P, max_iter), np.nan)
    active = np.isfinite(f.numpy()) & torch.isfinite(g).all(1).numpy()
    it = 0
    for it in range(1, max_iter + 1):
        if not active.any():
            it -= 1
            break
        act = torch.from_numpy(active)
        first = torch.clamp(1.0 / g.abs().sum(1), max=1.0)
        d = -(H @ g.unsqueeze(-1)).squeeze(-1)
        gd = _rowdot(g, d)
        restart = ~(gd < 0)
        if restart.any():
            # Not a descent direction: forget the curvature pairs, take a scaled gradient step.
            d = torch.where(col(restart), -col(first) * g, d)
            H = torch.where(restart.view(P, 1, 1), eye * col(col(first)), H)
            n_pairs = torch.where(restart, 0, n_pairs)
            gd = _rowdot(g, d)
        # Backtracking (Armijo) line search, each fit with its own step.
        step = torch.ones(P, dtype=theta.dtype)
        searching = act.clone()
        theta_new, f_new, g_new = theta.clone(), f.clone(), g.clone()
        for _ in range(30):
            trial = torch.where(col(searching), theta + col(step) * d, theta)
            ft, gt = f_train.value_and_grad(trial)
            ok = searching & torch.isfinite(ft) & torch.isfinite(gt).all(1) & (ft <= f + 1e-4 * step * gd)
            theta_new = torch.where(col(ok), trial, theta_new)
            f_new = torch.where(ok, ft, f_new)
            g_new = torch.where(col(ok), gt, g_new)
            searching &= ~ok
            if not searching.any():
                break
            step = torch.where(searching, 0.5 * step, step)
        moved = act & ~searching
        s, y = theta_new - theta, g_new - g
        sy = _rowdot(s, y)
        store = moved & (sy > 1e-10 * torch.sqrt(_rowdot(s, s) * _rowdot(y, y)))
        if store.any():
            # BFGS update of the inverse Hessian; the first pair also rescales it.
            r_ = 1.0 / torch.where(store, sy, 1.0)
            fresh = store & (n_pairs == 0)
            scale = sy / torch.where(store, _rowdot(y, y), 1.0)
            H0 = torch.where(fresh.view(P, 1, 1), eye * col(col(scale)), H)
            V = eye - col(col(r_)) * (s.unsqueeze(-1) * y.unsqueeze(-2))
            Hn = V @ H0 @ V.transpose(1, 2) + col(col(r_)) * (s.unsqueeze(-1) * s.unsqueeze(-2))
            H = torch.where(store.view(P, 1, 1), Hn, H)
            n_pairs = n_pairs + store.long()
        theta, f, g = theta_new, f_new, g_new
        with torch.no_grad():
            val = f_val(theta).numpy()
        mv = moved.numpy()
        hist_tr[mv, it - 1] = f.numpy()[mv]
        hist_va[mv, it - 1] = val[mv]
        improved = mv & (val < best_val)
        if improved.any():
            best_val[improved] = val[improved]
            best_it[improved] = it
            best = torch.where(col(torch.from_numpy(improved)), theta, best)
        run_best[:, it] = best_val
        active &= mv & ~_stalled(run_best, it, config)
    best_epoch = best_it
    params_best = [t.reshape((P,) + s) for t, s in zip(torch.split(best, f_train.sizes, dim=1), f_train.shapes)]
    return params_best, best_val, best_epoch, hist_tr[:, :it], hist_va[:, :it]


def _segments(Y, U, L, b):
    """Cut sequences into segments of `b` windows (``b + L`` samples), every window in one segment.

    A last segment per sequence ends at the last window when ``b`` does not
    divide the number of windows (its first windows then lie in two segments).
    """
    P, N, T, D = Y.shape
    W = T - L
    b = min(b, W)
    starts = list(range(0, W - b + 1, b))
    if starts[-1] + b < W:
        starts.append(W - b)
    ys = torch.stack([Y[:, :, s:s + b + L] for s in starts], dim=2)      # (P, N, S, b+L, D)
    us = torch.stack([U[:, :, s:s + b + L - 1] for s in starts], dim=2)
    return (ys.reshape(P, N * len(starts), b + L, D).contiguous(),
            us.reshape(P, N * len(starts), b + L - 1, U.shape[-1]).contiguous())


def _train_adam_segments(params, n_psi, data, seeds, config):
    """Adam on minibatches of short segments, cosine step size (``solver="segments"``).

    The fused :func:`_sequence_losses` on a segment of ``b`` windows encodes
    ``b + L`` samples instead of ``(L + 1) b``, and the segments are cut
    once, so a step of a few hundred windows costs little more than a step
    of 128 windows of :func:`_train_adam`. Each epoch uses every segment once.
    """
    P = len(seeds)
    L = config.horizon
    Y_tr, U_tr = _segments(*data["train"], L, config.segment_windows)
    Y_va, U_va = data["validation"]
    psi = [tuple(params[2 * i:2 * i + 2]) for i in range(n_psi)]
    dec = [tuple(params[2 * i:2 * i + 2]) for i in range(n_psi, (len(params) - 2) // 2)]
    A, Bm = params[-2:]
    weights = config.weights
    n_seq = Y_tr.shape[1]
    batch = min(config.batch_segments, n_seq)
    per_epoch = max(1, n_seq // batch)
    n_steps = min(config.max_steps, config.max_epochs * per_epoch)
    n_epochs = -(-n_steps // per_epoch)
    peak = config.resolved_lr
    opt = BatchedAdam(params, lr=peak)
    best = [p.detach().clone() for p in params]
    best_val = np.full(P, np.inf)
    best_epoch = np.zeros(P, dtype=np.int64)
    run_best = np.full((P, n_epochs + 1), np.inf)
    active = np.ones(P, dtype=bool)
    hist_tr = np.full((P, n_epochs), np.nan)
    hist_va = np.full((P, n_epochs), np.nan)
    ar = torch.arange(P)[:, None]
    shuffles = [np.random.default_rng([s, 13]) for s in seeds]
    step = 0
    for epoch in range(n_epochs):
        # Each fit shuffles its own segments, so a fit does not depend on its batch-mates.
        order = torch.from_numpy(np.stack([g.permutation(n_seq) for g in shuffles]))
        train_loss = torch.zeros(P, dtype=torch.float64)
        n_done = 0
        for k in range(per_epoch):
            if step >= n_steps:
                break
            opt.lr = 0.5 * peak * (1.0 + math.cos(math.pi * step / n_steps))
            sel = order[:, k * batch:(k + 1) * batch]
            opt.zero_grad()
            loss = _sequence_losses(psi, dec, A, Bm, Y_tr[ar, sel], U_tr[ar, sel], L, weights)
            loss.sum().backward()
            grads = torch.cat([p.grad.reshape(P, -1) for p in params], dim=1)
            finite = torch.isfinite(loss) & torch.isfinite(grads).all(1)
            opt.step(finite & torch.from_numpy(active))
            train_loss += loss.detach()
            step += 1
            n_done += 1
        with torch.no_grad():
            val = _sequence_losses(psi, dec, A, Bm, Y_va, U_va, L, weights).numpy()
        hist_tr[:, epoch] = np.where(active, train_loss.numpy() / max(n_done, 1), np.nan)
        hist_va[:, epoch] = np.where(active, val, np.nan)
        improved = active & (val < best_val)
        if improved.any():
            best_val[improved] = val[improved]
            best_epoch[improved] = epoch + 1
            m = torch.from_numpy(improved)
            with torch.no_grad():
                for b, p in zip(best, params):
                    b.copy_(select_policies(m, p, b))
        run_best[:, epoch + 1] = best_val
        active &= ~_stalled(run_best, epoch + 1, config)
        if not active.any():
            break
    n = epoch + 1
    return best, best_val, best_epoch, hist_tr[:, :n], hist_va[:, :n]


def _stalled(run_best, done, config):
    """Fits whose best held-out loss fell by less than `tol` (relative) in the last `patience` epochs."""
    if done < config.patience:
        return np.zeros(run_best.shape[0], dtype=bool)
    before = run_best[:, done - config.patience]
    with np.errstate(invalid="ignore"):
        return ~(run_best[:, done] < before * (1.0 - config.tol)) & np.isfinite(before)
