"""Batched policies whose mean is a ReLU MLP of the measurement: Koopman pole placement and plain MLPs.

A policy batch holds ``P`` independent policies with parameters stacked on
a leading axis, so that many seeds and targets train as one problem. Every
policy exposes its deterministic mean as a list of layers (see
:mod:`koopman_place.nn`), which the compiled rollout evaluates in C and
torch evaluates for the log-probabilities, so both use one definition.
"""

import numpy as np
import torch

from ._validation import _poly_from_canonical, check_pole_batch
from .acker import (
    _acker2_backward,
    _acker2_forward,
    _acker_backward,
    _acker_fast,
    _acker_forward,
    acker,
)
from .nn import batch_of_two, flatten_layers, mlp_forward
from .place import place, robust_gain_parameters

__all__ = ["PolicyBatch", "KoopmanPolicy", "MLPPolicy"]


class PolicyBatch:
    """Base class of ``P`` stacked policies ``u = mean(y)``.

    Subclasses store their trainable tensors in ``self.params`` (an ordered
    dict of float64 tensors with leading dimension ``P``) and implement
    :meth:`layers`.
    """

    kind = "base"

    def __init__(self, params):
        self.params = {k: v.detach().clone().to(torch.float64).requires_grad_(True)
                       for k, v in params.items()}
        sizes = {v.shape[0] for v in self.params.values()}
        if len(sizes) != 1:
            raise ValueError(f"all parameters need the same leading (policy) dimension, got {sizes}")

    @property
    def n_policies(self):
        """Number of stacked policies ``P``."""
        return next(iter(self.params.values())).shape[0]

    def layers(self, index=None):
        """The mean as MLP layers ``[(W (P, out, in), b (P, out)), ...]``, differentiable.

        Returns
        -------
        layers : list of (torch.Tensor, torch.Tensor)
        ok : torch.Tensor of bool, shape (P,)
            False where the layers could not be formed reliably (for the
            Koopman policy: an ill-conditioned controllability matrix).
        """
        raise NotImplementedError

    @property
    def layer_sizes(self):
        """Widths ``(D, ..., J)`` of the MLP that :meth:`layers` returns."""
        raise NotImplementedError

    def mean(self, y):
        """Deterministic control for measurements ``y`` of shape ``(P, M, D)`` -> ``(P, M, J)``."""
        layers, _ = self.layers()
        return mlp_forward(layers, y)

    def theta(self):
        """Flattened mean parameters ``(P, n_theta)`` for the compiled rollout."""
        with torch.no_grad():
            layers, _ = self.layers()
        return flatten_layers(layers)

    def _training_layers(self):
        """Detached layers, ``ok``, and ``backward(grads)`` that sets the parameters' ``.grad``.

        The trainer's path: it differentiates the loss in the layers by hand
        and hands the layer gradients to `backward`, which carries them to
        the parameters. This default runs autograd through :meth:`layers`;
        subclasses may chain by hand, with the same numbers.
        """
        layers, ok = self.layers()

        def backward(grads):
            outputs, grad_out = [], []
            for (W, b), (dW, db) in zip(layers, grads):
                for t, g in ((W, dW), (b, db)):
                    if t.requires_grad:
                        outputs.append(t)
                        grad_out.append(g)
            torch.autograd.backward(outputs, grad_out)
        return [(W.detach(), b.detach()) for W, b in layers], ok, backward

    def _extra_state(self):
        return {}

    def state_dict(self):
        """Plain-numpy description that :func:`policy_from_state` restores exactly."""
        return {"kind": self.kind,
                "params": {k: v.detach().numpy().copy() for k, v in self.params.items()},
                **self._extra_state()}

    def select(self, index):
        """A new batch of the policies at `index` (int or sequence), with copied parameters."""
        idx = np.atleast_1d(np.asarray(index, dtype=np.int64))
        state = self.state_dict()
        state["params"] = {k: v[idx] for k, v in state["params"].items()}
        for key in ("poles",):
            if key in state:
                state[key] = np.asarray(state[key])[idx]
        return policy_from_state(state)

    def load_params(self, params):
        """Copy `params` (dict of tensors or arrays of the same shapes) into this batch."""
        with torch.no_grad():
            for k, v in params.items():
                self.params[k].copy_(torch.as_tensor(np.asarray(v) if not torch.is_tensor(v) else v))


class KoopmanPolicy(PolicyBatch):
    """Koopman pole-placement policy ``u = -F(A, B) psi(y)``, batched, for any number of inputs.

    With one input (``J = 1``) the gain is Ackermann's, ``F = acker(A, B,
    poles)``. With ``J > 1`` inputs it is the Sylvester placement
    ``F = place(A, B, poles, G=G)`` (:func:`koopman_place.place`), whose
    free parameter ``G`` is learnt with ``psi``, ``A`` and ``B``; both
    place the target poles exactly on the latent model.

    Parameters
    ----------
    psi_layers : list of (W, b)
        The encoder ``psi``: ``(P, 8, D)``, ``(P, 8)``, ``(P, K, 8)``, ``(P, K)``
        for the paper's D -> 8 -> K network (any depth works).
    A : torch.Tensor, shape (P, K, K)
    B : torch.Tensor, shape (P, K, J)
    poles : array_like, shape (K,) or (P, K)
        Target closed-loop eigenvalues of every policy (conjugate-closed).
    max_cond : float, default 1e8
        Condition number above which a step is flagged (``ok`` False in
        :meth:`layers`) so that the trainer skips it: of the controllability
        matrix for ``J = 1``, of the closed-loop eigenvector matrix for
        ``J > 1`` (see :func:`koopman_place.place`).
    G : torch.Tensor, shape (P, J, K), optional
        Initial gain parameters for ``J > 1`` (ignored, and not stored, for
        ``J = 1``). Default: :func:`koopman_place.robust_gain_parameters`,
        a well-conditioned closed loop; use
        :func:`koopman_place.gain_parameters` to start at a given gain.

    Examples
    --------
    >>> import torch
    >>> from koopman_place.nn import mlp_init
    >>> psi = mlp_init((4, 8, 4), seeds=[0])
    >>> A = 0.9 * torch.eye(4, dtype=torch.float64)[None]
    >>> B = torch.tensor([[[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.5, 0.5]]], dtype=torch.float64)
    >>> A[0, 1, 0] = A[0, 3, 2] = 0.1
    >>> policy = KoopmanPolicy(psi, A, B, [0.5, 0.6, 0.7, 0.8])
    >>> policy.params["G"].shape
    torch.Size([1, 2, 4])
    >>> F, cond = policy.gain()
    >>> torch.linalg.eigvals(A[0] - B[0] @ F[0].detach()).real.sort().values
    tensor([0.5000, 0.6000, 0.7000, 0.8000], dtype=torch.float64)
    """

    kind = "koopman"

    def __init__(self, psi_layers, A, B, poles, max_cond=1e8, G=None):
        params = {}
        for i, (W, b) in enumerate(psi_layers):
            params[f"psi.{i}.weight"] = W
            params[f"psi.{i}.bias"] = b
        params["A"] = A
        params["B"] = B
        if tuple(A.shape[:1]) != tuple(B.shape[:1]) or A.ndim != 3 or B.ndim != 3:
            raise ValueError(f"A must be (P, K, K) and B (P, K, J), got {tuple(A.shape)} and "
                             f"{tuple(B.shape)}")
        P, K, J = B.shape
        if A.shape != (P, K, K) or J < 1:
            raise ValueError(f"A must be (P, K, K) and B (P, K, J), got {tuple(A.shape)} and "
                             f"{tuple(B.shape)}")
        poles = check_pole_batch(np.broadcast_to(np.asarray(poles, dtype=complex), (P, K)), n=K)
        if J > 1:
            if G is None:
                G = robust_gain_parameters(A.detach(), B.detach(), poles)
            G = torch.as_tensor(G, dtype=torch.float64)
            if G.shape != (P, J, K):
                raise ValueError(f"G must have shape (P, J, K) = ({P}, {J}, {K}), got "
                                 f"{tuple(G.shape)}")
            params["G"] = G
        super().__init__(params)
        self.poles = poles
        self._poles_t = torch.as_tensor(poles)
        # The poles are constants: validated once here, not at every step.
        self._betas = torch.from_numpy(_poly_from_canonical(poles))
        self.max_cond = float(max_cond)
        self.n_psi_layers = len(psi_layers)

    @property
    def K(self):
        """Dimension of the Koopman invariant subspace."""
        return self.params["A"].shape[-1]

    def psi_layers(self):
        return [(self.params[f"psi.{i}.weight"], self.params[f"psi.{i}.bias"])
                for i in range(self.n_psi_layers)]

    def psi(self, y):
        """Koopman embedding ``g = psi(y)``: ``(P, M, D)`` -> ``(P, M, K)``."""
        return mlp_forward(self.psi_layers(), y)

    @property
    def n_inputs(self):
        """Number of inputs ``J``."""
        return self.params["B"].shape[-1]

    def gain(self):
        """Gain ``F (P, J, K)`` and its condition number ``(P,)``, differentiable.

        Ackermann's for ``J = 1`` (the condition of the controllability
        matrix), :func:`koopman_place.place` with the learnt ``G`` for
        ``J > 1`` (the condition of the closed-loop eigenvectors).
        """
        if self.n_inputs == 1:
            return acker(self.params["A"], self.params["B"], self._poles_t,
                         max_cond=self.max_cond, safe=True)
        return place(self.params["A"], self.params["B"], self.poles, G=self.params["G"],
                     max_cond=self.max_cond, safe=True)

    @property
    def layer_sizes(self):
        W0 = self.params["psi.0.weight"]
        sizes = [W0.shape[2]] + [self.params[f"psi.{i}.weight"].shape[1]
                                 for i in range(self.n_psi_layers - 1)]
        return tuple(sizes) + (self.params["B"].shape[2],)

    def layers(self):
        if self.n_inputs > 1:
            W, b = self.psi_layers()[-1]
            F, cond = self.gain()
            last = (-(F @ W), -(F @ b.unsqueeze(-1)).squeeze(-1))
            ok = torch.isfinite(cond) & (cond <= self.max_cond)
            return self.psi_layers()[:-1] + [last], ok
        A, B, (W, b), betas = self.params["A"], self.params["B"], self.psi_layers()[-1], self._betas
        single = A.shape[0] == 1
        if single:
            A, B, W, b, betas = batch_of_two(A, B, W, b, betas)
        F, cond = _acker_fast(A, B, betas, self.max_cond)
        # u = -F (W h + b): the gain folds into the encoder's output layer.
        last = (-(F @ W), -(F @ b.unsqueeze(-1)).squeeze(-1))
        if single:
            last, cond = (last[0][:1], last[1][:1]), cond[:1]
        ok = torch.isfinite(cond) & (cond <= self.max_cond)
        return self.psi_layers()[:-1] + [last], ok

    def _training_layers(self):
        if type(self).layers is not KoopmanPolicy.layers or self.n_inputs > 1:
            # Several inputs: autograd through place(), whose K^2 x K^2
            # solves dominate anyway.
            return super()._training_layers()
        if self.K == 2:
            return self._training_layers_k2()
        # layers() with the chain rule written out: the same operations, so
        # the same numbers, without an autograd graph of small-matrix nodes.
        with torch.no_grad():
            A, B, (W, b), betas = (self.params["A"].detach(), self.params["B"].detach(),
                                   self.psi_layers()[-1], self._betas)
            W, b = W.detach(), b.detach()
            single = A.shape[0] == 1
            if single:
                A, B, W, b, betas = batch_of_two(A, B, W, b, betas)
            F, cond, saved = _acker_forward(A, B, betas, self.max_cond)
            last = (-(F @ W), -(F @ b.unsqueeze(-1)).squeeze(-1))
            if single:
                last, cond = (last[0][:1], last[1][:1]), cond[:1]
            ok = torch.isfinite(cond) & (cond <= self.max_cond)
        psi = [(Wi.detach(), bi.detach()) for Wi, bi in self.psi_layers()[:-1]]

        def backward(grads):
            with torch.no_grad():
                gW, gb = grads[-1]
                if single:
                    gW, gb = _pad_to_two(gW), _pad_to_two(gb)
                # last = -(F W), -(F b)
                gW, gb = -gW, -gb.unsqueeze(-1)
                gF = gW @ W.mT + gb @ b.unsqueeze(-1).mT
                g_last = (F.mT @ gW, (F.mT @ gb).squeeze(-1))
                gA, gB = _acker_backward(saved, gF)
                if single:
                    g_last, gA, gB = (g_last[0][:1], g_last[1][:1]), gA[:1], gB[:1]
                for i, (dW, db) in enumerate(list(grads[:-1]) + [g_last]):
                    self.params[f"psi.{i}.weight"].grad = dW
                    self.params[f"psi.{i}.bias"].grad = db
                self.params["A"].grad, self.params["B"].grad = gA, gB
        return psi + [last], ok, backward

    def _training_layers_k2(self):
        """:meth:`_training_layers` for K = 2: gain, fold and their chain rule elementwise in numpy.

        Elementwise arithmetic needs no batch-of-two detour to be independent
        of the batch, and on ``(P,)`` arrays it costs a fraction of the
        tensor kernels on stacks of 2 x 2 matrices.
        """
        A, B = self.params["A"].detach().numpy(), self.params["B"].detach().numpy()
        Wt, bt = self.psi_layers()[-1]
        W, b = Wt.detach().numpy(), bt.detach().numpy()
        F, cond, saved = _acker2_forward(A, B, self._betas.numpy(), self.max_cond)
        F0, F1 = F[:, 0, 0, None], F[:, 0, 1, None]
        # u = -F (W h + b): the gain folds into the encoder's output layer.
        W_last = -(F0 * W[:, 0] + F1 * W[:, 1])[:, None, :]
        b_last = -(F0[:, 0] * b[:, 0] + F1[:, 0] * b[:, 1])[:, None]
        ok = torch.from_numpy(np.isfinite(cond) & (cond <= self.max_cond))
        psi = [(Wi.detach(), bi.detach()) for Wi, bi in self.psi_layers()[:-1]]

        def backward(grads):
            gw = -grads[-1][0].numpy()[:, 0, :]
            gc = -grads[-1][1].numpy()[:, 0]
            # np.stack's layouts, filled directly (np.stack costs more than the copies).
            gF = np.empty((len(gc), 1, 2))
            gF[:, 0, 0] = (gw * W[:, 0]).sum(-1) + gc * b[:, 0]
            gF[:, 0, 1] = (gw * W[:, 1]).sum(-1) + gc * b[:, 1]
            gW = np.empty((gw.shape[0], 2, gw.shape[1]))
            np.multiply(F0, gw, out=gW[:, 0])
            np.multiply(F1, gw, out=gW[:, 1])
            gb = np.concatenate([F0 * gc[:, None], F1 * gc[:, None]], axis=1)
            gA, gB = _acker2_backward(saved, gF)
            n = self.n_psi_layers
            for i, (dW, db) in enumerate(grads[:-1]):
                self.params[f"psi.{i}.weight"].grad = dW
                self.params[f"psi.{i}.bias"].grad = db
            self.params[f"psi.{n - 1}.weight"].grad = torch.from_numpy(gW)
            self.params[f"psi.{n - 1}.bias"].grad = torch.from_numpy(gb)
            self.params["A"].grad = torch.from_numpy(gA)
            self.params["B"].grad = torch.from_numpy(gB)
        return psi + [(torch.from_numpy(W_last), torch.from_numpy(b_last))], ok, backward

    def _extra_state(self):
        return {"poles": self.poles.copy(), "max_cond": self.max_cond,
                "n_psi_layers": self.n_psi_layers}


class MLPPolicy(PolicyBatch):
    """Plain ReLU MLP policy ``u = mlp(y)`` (the RL baseline, and fixed linear feedback), batched.

    Parameters
    ----------
    layers : list of (W, b)
        Stacked layers from :func:`koopman_place.nn.mlp_init`.
    """

    kind = "mlp"

    def __init__(self, layers):
        params = {}
        for i, (W, b) in enumerate(layers):
            params[f"{i}.weight"] = W
            params[f"{i}.bias"] = b
        super().__init__(params)
        self.n_layers = len(layers)

    def _layers(self):
        return [(self.params[f"{i}.weight"], self.params[f"{i}.bias"]) for i in range(self.n_layers)]

    @property
    def layer_sizes(self):
        layers = self._layers()
        return (layers[0][0].shape[2],) + tuple(W.shape[1] for W, _ in layers)

    def layers(self):
        return self._layers(), torch.ones(self.n_policies, dtype=torch.bool)

    def _training_layers(self):
        if type(self).layers is not MLPPolicy.layers:
            return super()._training_layers()

        def backward(grads):
            for i, (dW, db) in enumerate(grads):
                self.params[f"{i}.weight"].grad = dW
                self.params[f"{i}.bias"].grad = db
        return ([(W.detach(), b.detach()) for W, b in self._layers()],
                torch.ones(self.n_policies, dtype=torch.bool), backward)

    def _extra_state(self):
        return {"n_layers": self.n_layers}


def _pad_to_two(g):
    """A gradient of a batch of one, as that of the batch of two it was computed in."""
    return torch.cat([g, torch.zeros_like(g)])


def policy_from_state(state):
    """Rebuild a policy batch from :meth:`PolicyBatch.state_dict`."""
    params = {k: torch.as_tensor(np.asarray(v), dtype=torch.float64)
              for k, v in state["params"].items()}
    kind = state["kind"]
    if kind == "koopman":
        n = int(state["n_psi_layers"])
        psi = [(params[f"psi.{i}.weight"], params[f"psi.{i}.bias"]) for i in range(n)]
        return KoopmanPolicy(psi, params["A"], params["B"], state["poles"],
                             max_cond=float(state["max_cond"]), G=params.get("G"))
    if kind == "mlp":
        n = int(state["n_layers"])
        return MLPPolicy([(params[f"{i}.weight"], params[f"{i}.bias"]) for i in range(n)])
    raise ValueError(f"unknown policy kind {kind!r} in saved state")
