"""The Q-network of every learner: an MLP with a hand-written forward and backward pass.

All tensors carry a leading batch-of-learners axis B: the sweep engine holds every
(seed, agent) learner in one set of tensors, an agent node holds a batch of one. A
learner's numbers depend only on its own slice and on the per-slice shapes
(``torch.bmm`` is batch-independent here, but not row-count independent), so both
runtimes compute bitwise-identical results when they call these functions with the
same per-slice shapes. No autograd: the update of SPEC section 2 (plain SGD on the
batch mean of ``(y - Q(o, a))**2``) is written out, which is both cheaper and exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from protocol.keyed_random import Purpose, uniforms

N_ACTIONS = 5


@dataclass
class QNet:
    """Weights of B networks ``obs -> hidden -> hidden -> 5`` with sigmoid units and output."""

    w1: torch.Tensor  # (B, D, H)
    b1: torch.Tensor  # (B, 1, H)
    w2: torch.Tensor  # (B, H, H)
    b2: torch.Tensor  # (B, 1, H)
    w3: torch.Tensor  # (B, H, A)
    b3: torch.Tensor  # (B, 1, A)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The parameters in a fixed order."""
        return (self.w1, self.b1, self.w2, self.b2, self.w3, self.b3)

    def clone(self) -> "QNet":
        """An independent copy (used for the target network)."""
        return QNet(*(t.clone() for t in self.tensors()))

    def select(self, rows: torch.Tensor) -> "QNet":
        """A copy of the networks at ``rows`` (int64 indices)."""
        return QNet(*(t.index_select(0, rows) for t in self.tensors()))

    def put(self, rows: torch.Tensor, other: "QNet") -> None:
        """Overwrite the networks at ``rows`` (int64 indices) with ``other``'s, in order."""
        for mine, theirs in zip(self.tensors(), other.tensors()):
            mine.index_copy_(0, rows, theirs)


def init_qnet(seeds: np.ndarray, agents: np.ndarray, obs_dim: int, hidden: int) -> QNet:
    """Initial weights from the keyed generator, uniform in +-1/sqrt(fan_in) as torch's Linear.

    Row b of the batch is the network of learner ``(seeds[b], agents[b])``.
    """
    shapes = [(obs_dim, hidden), (1, hidden), (hidden, hidden), (1, hidden), (hidden, N_ACTIONS), (1, N_ACTIONS)]
    fan_in = [obs_dim, obs_dim, hidden, hidden, hidden, hidden]
    total = sum(a * b for a, b in shapes)
    u = uniforms(np.asarray(seeds), np.asarray(agents), 0, 0, Purpose.INIT_WEIGHTS, total)  # (B, total)
    tensors, start = [], 0
    for (rows, cols), fan in zip(shapes, fan_in):
        bound = 1.0 / np.sqrt(fan)
        block = u[:, start : start + rows * cols].reshape(-1, rows, cols)
        tensors.append(torch.from_numpy(((2.0 * block - 1.0) * bound).astype(np.float32)))
        start += rows * cols
    return QNet(*tensors)


def _sigmoid_(z: torch.Tensor) -> torch.Tensor:
    """``1 / (1 + exp(-z))`` in place on a fresh contiguous float32 tensor.

    Computed with numpy: its float32 ``exp`` treats the tail of an array with the same SIMD
    kernel (masked loads) as the body, so an element's value does not depend on where it sits
    in the tensor. ``torch.sigmoid`` does not have that property (vector body, scalar tail,
    last-bit differences), which would make a learner's numbers depend on the batch it is in.
    """
    a = z.numpy()
    np.negative(a, out=a)
    np.exp(a, out=a)
    a += np.float32(1.0)
    np.divide(np.float32(1.0), a, out=a)
    return z


def forward(net: QNet, x: torch.Tensor) -> torch.Tensor:
    """Q-values (B, K, A) of observations ``x`` (B, K, D)."""
    h1 = _sigmoid_(torch.baddbmm(net.b1, x, net.w1))
    h2 = _sigmoid_(torch.baddbmm(net.b2, h1, net.w2))
    return _sigmoid_(torch.baddbmm(net.b3, h2, net.w3))


def sgd_step(net: QNet, x: torch.Tensor, actions: torch.Tensor, y: torch.Tensor, lr: float,
             rows: torch.Tensor | None = None) -> torch.Tensor:
    """One plain SGD step, in place, on ``mean_k (y - Q(x_k, a_k))**2`` for the networks of ``net``.

    ``x`` (B, K, D), ``actions`` (B, K) int64, ``y`` (B, K) float32. With ``rows`` (B,) bool only those
    networks change (the step of the others is scaled by 0, so their weights stay exactly as they were,
    and ``lr * 1.0 == lr`` keeps the changed ones bitwise equal to an unmasked step). Returns the loss (B,).
    """
    k = x.shape[1]
    h1 = _sigmoid_(torch.baddbmm(net.b1, x, net.w1))
    h2 = _sigmoid_(torch.baddbmm(net.b2, h1, net.w2))
    q = _sigmoid_(torch.baddbmm(net.b3, h2, net.w3))
    q_a = q.gather(2, actions.unsqueeze(2)).squeeze(2)  # (B, K)
    err = y - q_a
    # dL/dq_a = -2 (y - q_a) / K; through the output sigmoid q (1 - q); zero for actions not taken.
    dz3 = torch.zeros_like(q)
    dz3.scatter_(2, actions.unsqueeze(2), (-2.0 / k * err * q_a * (1.0 - q_a)).unsqueeze(2))
    dz2 = torch.bmm(dz3, net.w3.transpose(1, 2)) * h2 * (1.0 - h2)
    dz1 = torch.bmm(dz2, net.w2.transpose(1, 2)) * h1 * (1.0 - h1)
    grads = (
        torch.bmm(x.transpose(1, 2), dz1),
        dz1.sum(1, keepdim=True),
        torch.bmm(h1.transpose(1, 2), dz2),
        dz2.sum(1, keepdim=True),
        torch.bmm(h2.transpose(1, 2), dz3),
        dz3.sum(1, keepdim=True),
    )
    scale = lr if rows is None else (rows.to(x.dtype) * lr).view(-1, 1, 1)
    for param, grad in zip(net.tensors(), grads):
        param.sub_(grad * scale)
    return (err * err).mean(1)
