"""Adam over stacked parameters of many independent models, with a per-model update mask."""

import numpy as np
import torch

__all__ = ["BatchedAdam", "select_policies"]


class BatchedAdam:
    """Adam over stacked parameters with a per-policy update mask.

    Element-wise it is ``torch.optim.Adam`` (same formula, same defaults); a
    policy whose mask is False keeps its parameters, moments and step count,
    so a skipped step leaves no trace.

    Parameters
    ----------
    params : sequence of torch.Tensor
        Leaf tensors whose leading dimension ``P`` indexes the models.
    lr : float
    betas : (float, float)
    eps : float

    Notes
    -----
    The moments of all parameters live in one ``(P, n_params)`` buffer, so a
    step is a dozen torch operations however many parameter tensors there
    are; on the small networks of this toolbox the per-operation overhead,
    not the arithmetic, is the cost.
    """

    def __init__(self, params, lr=1e-3, betas=(0.9, 0.999), eps=1e-8):
        self.params = list(params)
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        P = self.params[0].shape[0]
        self._sizes = [p[0].numel() for p in self.params]
        n = sum(self._sizes)
        # The moments live in numpy: for the small models here a step is
        # dominated by per-operation overhead, which numpy keeps lower.
        self.m = np.zeros((P, n))
        self.v = np.zeros((P, n))
        self.steps = np.zeros(P)
        self._scratch = None

    @torch.no_grad()
    def flat_grad(self):
        """The gradients of all parameters as one ``(P, n_params)`` tensor (zero where None)."""
        P = self.m.shape[0]
        return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(P, -1)
                          for p in self.params], dim=1)

    @torch.no_grad()
    def step(self, mask, grad=None):
        """Apply one step to the policies where `mask` (bool, shape (P,)) is True.

        `grad` is :meth:`flat_grad` if the caller has it already (the trainer
        checks it for finiteness first); by default it is formed here.
        """
        g = (self.flat_grad() if grad is None else grad).to(torch.float64).numpy()
        mask = mask.numpy() if torch.is_tensor(mask) else np.asarray(mask, dtype=bool)
        self.steps += mask
        s = np.maximum(self.steps, 1.0)[:, None]
        bc1 = 1 - self.beta1 ** s
        bc2 = 1 - self.beta2 ** s
        b1, b2 = self.beta1, self.beta2
        m, v, t, update = self._buffers(g)
        # The new moments and the update in scratch arrays, the operations in the order of
        # (lr / bc1) * m / (sqrt(v) / sqrt(bc2) + eps), without temporaries.
        # Non-finite gradients only reach masked-out rows, which are discarded below.
        with np.errstate(invalid="ignore", over="ignore"):
            np.multiply(self.m, b1, out=m)
            np.multiply(g, 1 - b1, out=t)
            m += t
            np.multiply(self.v, b2, out=v)
            np.multiply(g, g, out=t)
            t *= 1 - b2
            v += t
            np.sqrt(v, out=update)
            update /= np.sqrt(bc2)
            update += self.eps
            np.divide(np.multiply(self.lr / bc1, m, out=t), update, out=update)
        if mask.all():
            # The scratch arrays become the moments; the old moments the next scratch.
            self.m, self._scratch[0] = m, self.m
            self.v, self._scratch[1] = v, self.v
        else:
            # A masked-out policy keeps its moments and parameters exactly.
            mk = mask[:, None]
            np.copyto(self.m, m, where=mk)
            np.copyto(self.v, v, where=mk)
            update[~mask] = 0.0
        k = 0
        for p, n in zip(self.params, self._sizes):
            if p.dtype == torch.float64 and p.is_contiguous():
                # Elementwise float64 subtraction: numpy's is torch's, bit for bit.
                a = p.detach().numpy().reshape(p.shape[0], n)
                np.subtract(a, update[:, k:k + n], out=a)
            else:
                with torch.no_grad():
                    p.sub_(torch.from_numpy(np.ascontiguousarray(update[:, k:k + n]))
                           .reshape(p.shape).to(p.dtype))
            k += n

    def _buffers(self, g):
        """Four scratch arrays shaped like the moments, reused across steps."""
        if self._scratch is None or self._scratch[0].shape != g.shape:
            self._scratch = [np.empty_like(self.m) for _ in range(4)]
        return self._scratch

    def zero_grad(self):
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def restore(self, which, best):
        """Policies `which` (bool, shape (P,)) back to `best` (one tensor per parameter), with
        fresh moments and step counts: a backtrack or a plateau decay."""
        mask = torch.from_numpy(np.asarray(which, dtype=bool))
        for b, p in zip(best, self.params):
            p.copy_(select_policies(mask, b, p))
        self.m[which] = 0.0
        self.v[which] = 0.0
        self.steps[which] = 0.0


def select_policies(mask, a, b):
    """Per policy (the leading dimension), `a` where `mask` is True and `b` elsewhere.

    Keeps the best parameters of a batch of policies (``select_policies(improved,
    params, best)``) or returns some of them to their best; `mask` is a bool
    tensor of shape ``(P,)``.
    """
    return torch.where(mask.view((-1,) + (1,) * (a.dim() - 1)), a, b)
