"""The torch path of the learner step: the Q-network's forward pass and plain-SGD step in torch and numpy.

It runs where the compiled kernel does not (agent_node/kernel.py: ``KTH_KERNEL=torch``, a CPU or a
learner shape the kernel does not serve); importing this module imports torch. Its parameters are torch
views of the numpy weights (:meth:`QNet.tensors`). A learner's numbers depend only on its own slice of
the batch and on the per-slice shapes (``torch.bmm`` is batch-independent here, but not row-count
independent), so both runtimes compute bitwise-identical results when they call these functions with
the same per-slice shapes. No autograd: the update of docs/spec.md section 2 (plain SGD on the batch
mean of ``(y - Q(o, a))**2``) is written out, which is both cheaper and exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from agent_node.qnet import QNet
from protocol.constants import N_ACTIONS


@dataclass
class Minibatch:
    """Transitions with a sample axis: (k, K, ...).

    The observations are tensors (the networks' inputs, views of the packed rows as the matmuls have
    always seen them); the rest are numpy arrays, used by cheap elementwise numpy code.
    """

    obs: torch.Tensor  # (k, K, D) float32
    action: np.ndarray  # (k, K) int64
    reward: np.ndarray  # (k, K) float32
    next_obs: torch.Tensor  # (k, K, D) float32
    next_mask: np.ndarray  # (k, K, 5) bool
    terminal: np.ndarray  # (k, K) bool

    @staticmethod
    def unpack(packed: np.ndarray, obs_dim: int) -> "Minibatch":
        """Split rows laid out as by :meth:`Transitions.pack`; the observations are tensor views of ``packed``."""
        d, p = obs_dim, packed
        return Minibatch(torch.from_numpy(p[..., :d]), p[..., 2 * d].astype(np.int64), p[..., 2 * d + 1],
                         torch.from_numpy(p[..., d : 2 * d]), p[..., 2 * d + 2 : 2 * d + 7] > 0.5,
                         p[..., 2 * d + 7] > 0.5)


def select(net: QNet, rows: np.ndarray) -> QNet:
    """A copy of the networks at ``rows`` (int64 indices), in torch-allocated memory."""
    index = torch.from_numpy(rows)
    return QNet.of_tensors(tuple(t.index_select(0, index) for t in net.tensors()))


def put(net: QNet, rows: np.ndarray, other: QNet) -> None:
    """Overwrite the networks at ``rows`` (int64 indices) of ``net`` with ``other``'s, in order."""
    index = torch.from_numpy(rows)
    for mine, theirs in zip(net.tensors(), other.tensors()):
        mine.index_copy_(0, index, theirs)


class _Workspace:
    """Buffers of one network batch for inputs of one shape (B, K, D), with numpy views of them.

    A torch call and a ``Tensor.numpy()`` call each cost microseconds, about as much as the work on
    these small tensors; reusing buffers (``out=``) and views saves most of that. Every buffer is a
    contiguous, torch-allocated tensor of the shape the fresh result had, so the kernels see the same
    layout and compute the same bits. The buffers of the backward pass are made at the first SGD step.
    """

    def __init__(self, net: QNet, b: int, k: int) -> None:
        self.b, self.k = b, k
        self.params = net.tensors()
        hidden = net.w1.shape[2]
        self.h1, self.h2 = torch.empty((b, k, hidden)), torch.empty((b, k, hidden))
        self.np_h1, self.np_h2 = self.h1.numpy(), self.h2.numpy()
        self.has_backward = False

    def add_backward(self, net: QNet) -> None:
        """Make the buffers and views :func:`sgd_step` uses besides those of the forward pass."""
        hidden = net.w1.shape[2]
        self.dz1, self.dz2 = torch.empty((self.b, self.k, hidden)), torch.empty((self.b, self.k, hidden))
        self.dz3 = torch.empty((self.b, self.k, N_ACTIONS))
        self.grads = tuple(torch.empty_like(t) for t in self.params)
        self.w2_t, self.w3_t = self.params[2].mT, self.params[4].mT
        self.np_dz1, self.np_dz2, self.np_dz3 = self.dz1.numpy(), self.dz2.numpy(), self.dz3.numpy()
        self.np_params = net.arrays()
        self.np_grads = tuple(t.numpy() for t in self.grads)
        self.row_starts = np.arange(self.b * self.k) * N_ACTIONS  # of each sample's Q row in the flat dz3
        self.has_backward = True


def _workspace(net: QNet, x: torch.Tensor) -> _Workspace:
    """The workspace of ``net`` for inputs shaped like ``x``, made at first use."""
    work = net.work.get(x.shape)
    if work is None:
        work = net.work[x.shape] = _Workspace(net, x.shape[0], x.shape[1])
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


def _hidden(work: _Workspace, x: torch.Tensor) -> None:
    """The two hidden layers of ``x`` into ``work.h1`` and ``work.h2``."""
    w1, b1, w2, b2 = work.params[:4]
    torch.baddbmm(b1, x, w1, out=work.h1)
    _sigmoid_(work.np_h1)
    torch.baddbmm(b2, work.h1, w2, out=work.h2)
    _sigmoid_(work.np_h2)


def forward(net: QNet, x: torch.Tensor) -> torch.Tensor:
    """Q-values (B, K, A) of observations ``x`` (B, K, D), as a new tensor."""
    with torch.inference_mode():
        work = _workspace(net, x)
        _hidden(work, x)
        q = torch.baddbmm(work.params[5], work.h2, work.params[4])
    _sigmoid_(q.numpy())
    return q


def q_values(net: QNet, obs: np.ndarray) -> np.ndarray:
    """(K, 5) Q-values of ``obs`` (K, D) float32, one observation per network of ``net`` (K networks)."""
    return forward(net, torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)).unsqueeze(1)).numpy()[:, 0]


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
        _hidden(work, x)
        torch.baddbmm(work.params[5], work.h2, work.params[4], out=work.dz3)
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
