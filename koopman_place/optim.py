"""Adam over stacked parameters of many independent models, with a per-model update mask."""

import torch

__all__ = ["BatchedAdam"]


class BatchedAdam:
    """Adam over stacked parameters with a per-policy update mask.

    Element-wise it is ``torch.optim.Adam`` (same formula, same defaults); a
    policy whose mask is False keeps its parameters, moments and step count,
    so a skipped step leaves no trace.
    """

    def __init__(self, params, lr=1e-3, betas=(0.9, 0.999), eps=1e-8):
        self.params = list(params)
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.steps = torch.zeros(self.params[0].shape[0], dtype=torch.float64)

    @torch.no_grad()
    def step(self, mask):
        """Apply one step to the policies where `mask` (bool, shape (P,)) is True."""
        self.steps += mask.to(torch.float64)
        s = torch.clamp(self.steps, min=1.0)
        bc1 = 1 - self.beta1 ** s
        bc2 = 1 - self.beta2 ** s
        for p, m, v in zip(self.params, self.m, self.v):
            shape = (-1,) + (1,) * (p.dim() - 1)
            mk = mask.view(shape)
            g = p.grad if p.grad is not None else torch.zeros_like(p)
            g = torch.where(mk, g, torch.zeros((), dtype=g.dtype))
            m.copy_(torch.where(mk, m * self.beta1 + g * (1 - self.beta1), m))
            v.copy_(torch.where(mk, v * self.beta2 + g * g * (1 - self.beta2), v))
            denom = (v.sqrt() / bc2.sqrt().view(shape)) + self.eps
            update = (self.lr / bc1).view(shape) * m / denom
            p.copy_(torch.where(mk, p - update, p))

    def zero_grad(self):
        for p in self.params:
            p.grad = None
