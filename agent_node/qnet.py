"""The Q-network of every learner: an MLP with a hand-written forward and backward pass.

All tensors carry a leading batch-of-learners axis B: the sweep engine holds every
(seed, agent) learner in one set of tensors, an agent node holds a batch of one. A
learner's numbers depend only on its own slice and on the per-slice shapes
(``torch.bmm`` is batch-independent here, but not row-count independent), so both
runtimes compute bitwise-identical results when they call these functions with the
same per-slice shapes. No autograd: the update of docs/spec.md section 2 (plain SGD on the
batch mean of ``(y - Q(o, a))**2``) is written out, which is both cheaper and exact.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from protocol.constants import N_ACTIONS
from protocol.keyed_random import Purpose, uniforms


@dataclass
class QNet:
    """Weights of B networks ``obs -> hidden -> hidden -> 5`` with sigmoid units and output.

    The weights are only ever changed in place (never rebound), so the per-input-shape
    :class:`_Workspace` kept here (views of them, buffers for the passes) stays valid.
    """

    w1: torch.Tensor  # (B, D, H)
    b1: torch.Tensor  # (B, 1, H)
    w2: torch.Tensor  # (B, H, H)
    b2: torch.Tensor  # (B, 1, H)
    w3: torch.Tensor  # (B, H, A)
    b3: torch.Tensor  # (B, 1, A)
    _work: dict[tuple[int, ...], "_Workspace"] = field(default_factory=dict, init=False, repr=False, compare=False)
    _arrays: tuple[np.ndarray, ...] | None = field(default=None, init=False, repr=False, compare=False)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The parameters in a fixed order."""
        return (self.w1, self.b1, self.w2, self.b2, self.w3, self.b3)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """numpy views of :meth:`tensors` (the same memory; the compiled kernel's inputs)."""
        if self._arrays is None:
            self._arrays = tuple(t.numpy() for t in self.tensors())
        return self._arrays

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


class _Workspace:
    """Buffers of one network batch for inputs of one shape (B, K, D), with numpy views of them.

    A torch call and a ``Tensor.numpy()`` call each cost microseconds, about as much as the work on
    these small tensors; reusing buffers (``out=``) and views saves most of that. Every buffer is a
    contiguous, torch-allocated tensor of the shape the fresh result had, so the kernels see the same
    layout and compute the same bits. The buffers of the backward pass are made at the first SGD step.
    """

    def __init__(self, net: QNet, b: int, k: int) -> None:
        self.b, self.k = b, k
        hidden = net.w1.shape[2]
        self.h1, self.h2 = torch.empty((b, k, hidden)), torch.empty((b, k, hidden))
        self.np_h1, self.np_h2 = self.h1.numpy(), self.h2.numpy()
        self.has_backward = False

    def add_backward(self, net: QNet) -> None:
        """Make the buffers and views :func:`sgd_step` uses besides those of the forward pass."""
        hidden = net.w1.shape[2]
        self.dz1, self.dz2 = torch.empty((self.b, self.k, hidden)), torch.empty((self.b, self.k, hidden))
        self.dz3 = torch.empty((self.b, self.k, N_ACTIONS))
        self.grads = tuple(torch.empty_like(t) for t in net.tensors())
        self.w2_t, self.w3_t = net.w2.mT, net.w3.mT
        self.np_dz1, self.np_dz2, self.np_dz3 = self.dz1.numpy(), self.dz2.numpy(), self.dz3.numpy()
        self.np_params = tuple(t.numpy() for t in net.tensors())
        self.np_grads = tuple(t.numpy() for t in self.grads)
        self.row_starts = np.arange(self.b * self.k) * N_ACTIONS  # of each sample's Q row in the flat dz3
        self.has_backward = True


def _workspace(net: QNet, x: torch.Tensor) -> _Workspace:
    """The workspace of ``net`` for inputs shaped like ``x``, made at first use."""
    work = net._work.get(x.shape)
    if work is None:
        work = net._work[x.shape] = _Workspace(net, x.shape[0], x.shape[1])
    return work


def _sigmoid_(a: np.ndarray) -> None:
    """``1 / (1 + exp(-z))`` in place on a float32 array.

    Computed with numpy: its float32 ``exp`` treats the tail of an array with the same SIMD
    kernel (masked loads) as the body, so an element's value does not depend on where it sits
    in the tensor. ``torch.sigmoid`` does not have that property (vector body, scalar tail,
    last-bit differences), which would make a learner's numbers depend on the batch it is in.
    """
    np.negative(a, out=a)
    np.exp(a, out=a)
    a += np.float32(1.0)
    np.reciprocal(a, out=a)  # a true division, as 1 / a (checked bit for bit over float32 patterns)


def _hidden(net: QNet, work: _Workspace, x: torch.Tensor) -> None:
    """The two hidden layers of ``x`` into ``work.h1`` and ``work.h2``."""
    torch.baddbmm(net.b1, x, net.w1, out=work.h1)
    _sigmoid_(work.np_h1)
    torch.baddbmm(net.b2, work.h1, net.w2, out=work.h2)
    _sigmoid_(work.np_h2)


def forward(net: QNet, x: torch.Tensor) -> torch.Tensor:
    """Q-values (B, K, A) of observations ``x`` (B, K, D), as a new tensor."""
    with torch.inference_mode():
        work = _workspace(net, x)
        _hidden(net, work, x)
        q = torch.baddbmm(net.b3, work.h2, net.w3)
    _sigmoid_(q.numpy())
    return q


def sgd_step(net: QNet, x: torch.Tensor, actions: np.ndarray, y: np.ndarray, lr: float,
             rows: np.ndarray | None = None) -> np.ndarray:
    """One plain SGD step, in place, on ``mean_k (y - Q(x_k, a_k))**2`` for the networks of ``net``.

    ``x`` (B, K, D), ``actions`` (B, K) int64, ``y`` (B, K) float32. With ``rows`` (B,) bool only those
    networks change (the step of the others is scaled by 0, so their weights stay exactly as they were,
    and ``lr * 1.0 == lr`` keeps the changed ones bitwise equal to an unmasked step). Returns the errors
    ``y - Q(x, a)`` (B, K) before the step (the loss is their mean square).

    The matmuls and the bias sums are torch's (their kernels fix the rounding); the elementwise work is
    numpy on views of the same memory (exact per element), in the original evaluation order of every
    element: ``-2/K * err * q_a * (1 - q_a)`` and ``g * h * (1 - h)`` are left to right.
    """
    k = x.shape[1]
    with torch.inference_mode():
        work = _workspace(net, x)
        if not work.has_backward:
            work.add_backward(net)
        _hidden(net, work, x)
        torch.baddbmm(net.b3, work.h2, net.w3, out=work.dz3)
        q = work.np_dz3.reshape(-1)  # q, overwritten below by dL/dz3
        _sigmoid_(q)
        taken = work.row_starts + actions.reshape(-1)
        q_a = q[taken].reshape(actions.shape)
        err = y - q_a
        # dL/dq_a = -2 (y - q_a) / K; through the output sigmoid q (1 - q); zero for actions not taken.
        q.fill(0.0)
        q[taken] = (-2.0 / k * err * q_a * (1.0 - q_a)).reshape(-1)
        torch.bmm(work.dz3, work.w3_t, out=work.dz2)
        _times_sigmoid_slope_(work.np_dz2, work.np_h2)
        torch.bmm(work.dz2, work.w2_t, out=work.dz1)
        _times_sigmoid_slope_(work.np_dz1, work.np_h1)
        g = work.grads
        torch.bmm(x.mT, work.dz1, out=g[0])
        torch.sum(work.dz1, 1, keepdim=True, out=g[1])
        torch.bmm(work.h1.mT, work.dz2, out=g[2])
        torch.sum(work.dz2, 1, keepdim=True, out=g[3])
        torch.bmm(work.h2.mT, work.dz3, out=g[4])
        torch.sum(work.dz3, 1, keepdim=True, out=g[5])
    scale = lr if rows is None else (rows.astype(np.float32) * lr).reshape(-1, 1, 1)
    for param, grad in zip(work.np_params, work.np_grads):
        grad *= scale
        param -= grad
    return err


def _times_sigmoid_slope_(g: np.ndarray, h: np.ndarray) -> None:
    """``g * h * (1 - h)`` (in that order) in place on ``g``: back through a sigmoid unit of output ``h``."""
    g *= h
    g *= np.float32(1.0) - h
