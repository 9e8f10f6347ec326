"""The one MLP builder: stacked ReLU networks for many independent models at once.

Every network of the toolbox (the Koopman encoder ``psi``, the SN decoder,
the RL policy) is a ReLU MLP with a linear output layer. It is stored as a
list of layers ``(W, b)`` with ``W`` of shape ``(P, out, in)`` and ``b`` of
shape ``(P, out)``, where ``P`` independent models are trained side by side
in one batched problem. The same flattened layout is evaluated in CasADi
inside the compiled closed-loop rollout, so it is defined here once.
"""

import math

import casadi as ca
import numpy as np
import torch

__all__ = ["mlp_init", "mlp_forward", "flatten_layers", "n_layer_params", "mlp_casadi",
           "generator_for", "batch_of_two"]


def generator_for(seed):
    """A ``torch.Generator`` seeded from an int or a ``numpy.random.Generator``."""
    if isinstance(seed, torch.Generator):
        return seed
    if isinstance(seed, np.random.Generator):
        seed = int(seed.integers(2**63 - 1))
    g = torch.Generator()
    g.manual_seed(int(seed))
    return g


def mlp_init(sizes, seeds, dtype=torch.float64):
    """Initialise `P` independent ReLU MLPs with layer widths `sizes`.

    Each model is drawn from its own seed as ``torch.nn.Linear`` would draw
    it (uniform in ``+-1/sqrt(fan_in)`` for weights and biases), so a model
    does not depend on which other models share its batch.

    Parameters
    ----------
    sizes : sequence of int
        ``(in, hidden..., out)``, e.g. ``(2, 8, 2)`` for ``psi``.
    seeds : sequence of int or numpy.random.Generator
        One per model; ``P = len(seeds)``.
    dtype : torch.dtype, default float64

    Returns
    -------
    list of (W, b)
        ``W`` of shape ``(P, out, in)``, ``b`` of shape ``(P, out)``, leaf
        tensors with ``requires_grad=True``.

    Examples
    --------
    >>> layers = mlp_init((2, 8, 2), seeds=[0, 1, 2])
    >>> [tuple(W.shape) for W, b in layers]
    [(3, 8, 2), (3, 2, 8)]
    """
    sizes = tuple(int(s) for s in sizes)
    if len(sizes) < 2 or min(sizes) < 1:
        raise ValueError(f"sizes must list at least two positive widths, got {sizes}")
    gens = [generator_for(s) for s in seeds]
    if not gens:
        raise ValueError("seeds must not be empty")
    per_model = []
    for g in gens:
        layers = []
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / math.sqrt(fan_in)
            W = (torch.rand(fan_out, fan_in, generator=g, dtype=torch.float64) * 2 - 1) * bound
            b = (torch.rand(fan_out, generator=g, dtype=torch.float64) * 2 - 1) * bound
            layers.append((W, b))
        per_model.append(layers)
    out = []
    for i in range(len(sizes) - 1):
        W = torch.stack([m[i][0] for m in per_model]).to(dtype).requires_grad_(True)
        b = torch.stack([m[i][1] for m in per_model]).to(dtype).requires_grad_(True)
        out.append((W, b))
    return out


def mlp_forward(layers, y):
    """Evaluate stacked MLPs: ReLU after every layer but the last.

    Parameters
    ----------
    layers : list of (W, b)
        ``W (P, out, in)``, ``b (P, out)``.
    y : torch.Tensor, shape (P, M, in)

    Returns
    -------
    torch.Tensor, shape (P, M, out)
    """
    single = y.shape[0] == 1
    if single:
        y, *flat = batch_of_two(y, *[t for layer in layers for t in layer])
        layers = list(zip(flat[::2], flat[1::2]))
    h = y
    last = len(layers) - 1
    for i, (W, b) in enumerate(layers):
        h = torch.baddbmm(b.unsqueeze(1), h, W.transpose(1, 2))
        if i < last:
            h = torch.relu(h)
    return h[:1] if single else h


def batch_of_two(*tensors):
    """Expand tensors with a leading (model) dimension of 1 to 2, as views.

    MKL computes a batch of one on its plain-GEMM path, which rounds
    differently from its batched path. Evaluating a single model as a batch
    of two (and keeping the first) makes a model's numbers independent of
    how many models share its batch, which the engine relies on.
    """
    return [t.expand(2, *t.shape[1:]) for t in tensors]


def n_layer_params(sizes):
    """Number of parameters of one MLP with widths `sizes`."""
    return sum((i + 1) * o for i, o in zip(sizes[:-1], sizes[1:]))


def flatten_layers(layers):
    """Flatten stacked layers to ``(P, n_params)`` float64 numpy, row-major ``W`` then ``b`` per layer.

    This is the layout :func:`mlp_casadi` reads.
    """
    parts = []
    for W, b in layers:
        parts.append(W.detach().reshape(W.shape[0], -1))
        parts.append(b.detach())
    return np.ascontiguousarray(torch.cat(parts, dim=1).to(torch.float64).numpy())


def mlp_casadi(theta, sizes, y, relu=None):
    """Symbolic MLP on CasADi vector `y` with flattened parameters `theta` (see :func:`flatten_layers`).

    `relu` replaces ``fmax(h, 0)`` (same values); the adjoint uses
    ``if_else(h > 0, h, 0)``, whose derivative at 0 is torch's 0 rather than
    CasADi's 0.5.
    """
    k = 0
    h = y
    last = len(sizes) - 2
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        # CasADi reshapes column-major, so a row-major (out, in) block reads as W^T.
        W = ca.reshape(theta[k:k + fan_in * fan_out], fan_in, fan_out).T
        k += fan_in * fan_out
        b = theta[k:k + fan_out]
        k += fan_out
        h = ca.mtimes(W, h) + b
        if i < last:
            h = ca.fmax(h, 0) if relu is None else relu(h)
    return h
