"""The hand-written Q-network and its plain-SGD step (docs/spec.md section 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agent_node.qnet import QNet, init_qnet
from agent_node.qnet_torch import forward, put, select, sgd_step
from protocol.constants import N_ACTIONS


def t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32)


def arr(values) -> np.ndarray:
    return np.array(values, dtype=np.float32)


def step(net: QNet, x: torch.Tensor, actions: torch.Tensor, y: torch.Tensor, lr: float,
         rows: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`sgd_step` on tensors; returns the loss ``mean_k err**2`` (B,) from the errors it returns."""
    err = sgd_step(net, x, actions.numpy(), y.numpy(), lr, None if rows is None else rows.numpy())
    assert err.shape == tuple(y.shape)
    return torch.from_numpy((err * err).mean(1))


def sig(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def tiny_net() -> QNet:
    """obs_dim 2, hidden 1, one network, weights chosen so that every pre-activation is 0."""
    return QNet(
        w1=arr([[[0.0], [0.7]]]),  # (1, 2, 1)
        b1=arr([[[0.0]]]),
        w2=arr([[[2.0]]]),
        b2=arr([[[-1.0]]]),
        w3=arr([[[0.0, 0.0, 2.0, 0.0, 0.0]]]),  # (1, 1, 5)
        b3=arr([[[0.3, 0.0, -1.0, 0.0, 0.0]]]),
    )


def test_forward_tiny_network_by_hand():
    # x = (1, 0): z1 = 1*0 + 0*0.7 + 0 = 0 -> h1 = 0.5; z2 = 2*0.5 - 1 = 0 -> h2 = 0.5;
    # z3 = w3 * 0.5 + b3 = (0.3, 0, 0, 0, 0) -> q = (sig(0.3), .5, .5, .5, .5)
    q = forward(tiny_net(), t([[[1.0, 0.0]]]))
    assert q.shape == (1, 1, 5)
    assert q[0, 0].tolist() == pytest.approx([sig(0.3), 0.5, 0.5, 0.5, 0.5], abs=1e-7)


def test_sgd_step_tiny_network_hand_derived_gradient():
    net = tiny_net()
    x, a, y = t([[[1.0, 0.0]]]), torch.tensor([[2]]), t([[1.0]])
    loss = step(net, x, a, y, lr=0.5)
    # q_a = 0.5, loss = (1 - 0.5)**2 = 0.25 (no 1/2 factor; with it this would be 0.125)
    assert loss.tolist() == [0.25]
    # dL/dq = -2 (y - q) / K = -2 * 0.5 / 1 = -1
    # dz3_a = -1 * q (1 - q) = -1 * 0.25 = -0.25
    #   grad w3[0, 2] = h2 * dz3 = 0.5 * -0.25 = -0.125 -> 2 - 0.5 * -0.125 = 2.0625
    #   grad b3[2] = -0.25                               -> -1 + 0.125   = -0.875
    # dz2 = dz3 * w3[0, 2] * h2 (1 - h2) = -0.25 * 2 * 0.25 = -0.125
    #   grad w2 = h1 * dz2 = 0.5 * -0.125 = -0.0625      -> 2 + 0.03125  = 2.03125
    #   grad b2 = -0.125                                 -> -1 + 0.0625  = -0.9375
    # dz1 = dz2 * w2 * h1 (1 - h1) = -0.125 * 2 * 0.25 = -0.0625
    #   grad w1 = x^T dz1 = (-0.0625, 0)                 -> (0.03125, 0.7)
    #   grad b1 = -0.0625                                -> 0.03125
    # Actions not taken get no gradient: w3, b3 of actions 0, 1, 3, 4 unchanged.
    assert net.w3[0, 0].tolist() == [0.0, 0.0, 2.0625, 0.0, 0.0]
    assert net.b3[0, 0].tolist() == [pytest.approx(0.3), 0.0, -0.875, 0.0, 0.0]
    assert net.b3[0, 0, 0].item() == t(0.3).item()  # bit-identical
    assert net.w2.item() == 2.03125
    assert net.b2.item() == -0.9375
    assert net.w1[0, :, 0].tolist() == [0.03125, t(0.7).item()]
    assert net.b1.item() == 0.03125


def test_sgd_step_is_batch_mean_not_sum():
    # Two copies of the same sample: the mean gives exactly the K = 1 update (a sum would double it).
    one, two = tiny_net(), tiny_net()
    step(one, t([[[1.0, 0.0]]]), torch.tensor([[2]]), t([[1.0]]), 0.5)
    loss = step(two, t([[[1.0, 0.0], [1.0, 0.0]]]), torch.tensor([[2, 2]]), t([[1.0, 1.0]]), 0.5)
    assert loss.tolist() == [0.25]  # mean of 0.25, 0.25
    for p, q in zip(one.tensors(), two.tensors()):
        assert torch.equal(p, q)
    # Opposite errors (y = 1 and y = 0 at q = 0.5): the gradients cancel, the loss is (.25 + .25) / 2.
    net = tiny_net()
    loss = step(net, t([[[1.0, 0.0], [1.0, 0.0]]]), torch.tensor([[2, 2]]), t([[1.0, 0.0]]), 0.5)
    assert loss.tolist() == [0.25]
    for p, q in zip(net.tensors(), tiny_net().tensors()):
        assert torch.equal(p, q)


def test_sgd_step_hidden2_against_math_chain_rule():
    # obs_dim 2, hidden 2, K = 2 samples with different actions; the chain rule written out in floats.
    w1 = [[0.3, -0.6], [0.9, 0.2]]
    b1 = [0.1, -0.2]
    w2 = [[0.5, -0.4], [-0.7, 0.8]]
    b2 = [0.05, 0.15]
    w3 = [[0.2, -0.3, 0.6, 0.0, -0.9], [0.4, 0.7, -0.5, 0.3, 0.1]]
    b3 = [0.0, 0.1, -0.1, 0.2, -0.2]
    xs = [[1.0, 0.5], [0.25, 1.0]]
    acts = [1, 4]
    ys = [0.9, 0.1]
    lr, K, H = 0.5, 2, 2
    net = QNet(arr([w1]), arr([[b1]]), arr([w2]), arr([[b2]]), arr([w3]), arr([[b3]]))

    g = {"w1": [[0.0] * H for _ in range(2)], "b1": [0.0] * H, "w2": [[0.0] * H for _ in range(H)],
         "b2": [0.0] * H, "w3": [[0.0] * 5 for _ in range(H)], "b3": [0.0] * 5}
    losses = []
    for x, a, y in zip(xs, acts, ys):
        h1 = [sig(sum(x[i] * w1[i][j] for i in range(2)) + b1[j]) for j in range(H)]
        h2 = [sig(sum(h1[i] * w2[i][j] for i in range(H)) + b2[j]) for j in range(H)]
        q = [sig(sum(h2[i] * w3[i][c] for i in range(H)) + b3[c]) for c in range(5)]
        losses.append((y - q[a]) ** 2)
        d3 = [0.0] * 5
        d3[a] = -2.0 / K * (y - q[a]) * q[a] * (1 - q[a])
        d2 = [sum(d3[c] * w3[j][c] for c in range(5)) * h2[j] * (1 - h2[j]) for j in range(H)]
        d1 = [sum(d2[c] * w2[j][c] for c in range(H)) * h1[j] * (1 - h1[j]) for j in range(H)]
        for i in range(2):
            for j in range(H):
                g["w1"][i][j] += x[i] * d1[j]
        for j in range(H):
            g["b1"][j] += d1[j]
            g["b2"][j] += d2[j]
            for c in range(H):
                g["w2"][j][c] += h1[j] * d2[c]
            for c in range(5):
                g["w3"][j][c] += h2[j] * d3[c]
        for c in range(5):
            g["b3"][c] += d3[c]

    loss = step(net, t([xs]), torch.tensor([acts]), t([ys]), lr)
    assert loss.item() == pytest.approx(sum(losses) / K, abs=1e-7)
    want = {
        "w1": np.array(w1) - lr * np.array(g["w1"]),
        "b1": np.array(b1) - lr * np.array(g["b1"]),
        "w2": np.array(w2) - lr * np.array(g["w2"]),
        "b2": np.array(b2) - lr * np.array(g["b2"]),
        "w3": np.array(w3) - lr * np.array(g["w3"]),
        "b3": np.array(b3) - lr * np.array(g["b3"]),
    }
    for name, param in zip(("w1", "b1", "w2", "b2", "w3", "b3"), net.tensors()):
        np.testing.assert_allclose(param[0].squeeze(0).numpy() if name.startswith("b") else param[0].numpy(),
                                   want[name], atol=2e-7, err_msg=name)
    # actions 0, 2, 3 were not taken: their b3 are unchanged
    assert [net.b3[0, 0, c].item() for c in (0, 2, 3)] == [t(v).item() for v in (0.0, -0.1, 0.2)]


def random_net(b: int, obs_dim: int = 28, hidden: int = 36, seed0: int = 0) -> QNet:
    return init_qnet(np.arange(seed0, seed0 + b), np.zeros(b, dtype=np.int64), obs_dim, hidden)


def test_sgd_step_matches_torch_autograd_on_random_networks():
    b, k, d = 3, 32, 28
    net = random_net(b)
    gen = torch.Generator().manual_seed(1)
    x = torch.rand((b, k, d), generator=gen)
    actions = torch.randint(0, N_ACTIONS, (b, k), generator=gen)
    y = torch.rand((b, k), generator=gen)

    params = [p.clone().requires_grad_(True) for p in net.tensors()]
    w1, b1, w2, b2, w3, b3 = params
    h1 = torch.sigmoid(x @ w1 + b1)
    h2 = torch.sigmoid(h1 @ w2 + b2)
    q = torch.sigmoid(h2 @ w3 + b3)
    q_a = q.gather(2, actions.unsqueeze(2)).squeeze(2)
    per_net = ((y - q_a) ** 2).mean(1)  # Eq. 5, no 1/2 factor
    per_net.sum().backward()  # the networks are independent: the sum's gradient is each one's own

    loss = step(net, x, actions, y, lr=0.5)
    torch.testing.assert_close(loss, per_net.detach(), rtol=0, atol=1e-6)
    for name, mine, ref in zip(("w1", "b1", "w2", "b2", "w3", "b3"), net.tensors(), params):
        torch.testing.assert_close(mine, (ref - 0.5 * ref.grad).detach(), rtol=0, atol=2e-6, msg=name)


def _check_batch_independence(b: int, k: int) -> None:
    d = 28
    net = random_net(b, seed0=11)
    gen = torch.Generator().manual_seed(b * 100 + k)
    x = torch.rand((b, k, d), generator=gen)
    actions = torch.randint(0, N_ACTIONS, (b, k), generator=gen)
    y = torch.rand((b, k), generator=gen)
    singles = [select(net, np.array([r])) for r in range(b)]
    q_all = forward(net, x)
    loss_all = step(net, x, actions, y, 0.5)
    for r in range(b):
        one = singles[r]
        assert torch.equal(forward(one, x[r : r + 1]), q_all[r : r + 1]), f"forward row {r}"
        loss = step(one, x[r : r + 1], actions[r : r + 1], y[r : r + 1], 0.5)
        assert torch.equal(loss, loss_all[r : r + 1]), f"loss row {r}"
        for mine, whole in zip(one.tensors(), net.tensors()):
            assert torch.equal(mine, whole[r : r + 1]), f"weights row {r}"


@pytest.mark.parametrize("b", [2, 7, 90])
def test_batch_independence_replay_minibatch(b):
    # What makes the in-process engine (B = seeds x agents) and an agent node (B = 1) agree bitwise:
    # row b of a batched forward / update equals the same call on a batch of one. K = 32 (replay).
    _check_batch_independence(b, 32)


def test_batch_independence_single_sample():
    # K = 1: the shapes of decide()/answer() (one observation) and of KT-Hybrid's online update.
    # Regression: with torch.sigmoid on (B, 1, 36) / (B, 1, 5) tensors this failed, because torch's
    # vectorised sigmoid body (2 x 16 floats per iteration on AVX-512) and its scalar tail loop differ
    # in the last bit, so a row's values depended on where it sat in the batch.
    _check_batch_independence(90, 1)


def test_sgd_step_row_mask_moves_only_selected_networks():
    # rows = (True, False, True): networks 0 and 2 take exactly the unmasked step, network 1 is unchanged
    net = random_net(3)
    before = net.clone()
    plain = net.clone()
    gen = torch.Generator().manual_seed(4)
    x = torch.rand((3, 32, 28), generator=gen)
    a = torch.randint(0, 5, (3, 32), generator=gen)
    y = torch.rand((3, 32), generator=gen)
    step(plain, x, a, y, 0.5)
    step(net, x, a, y, 0.5, torch.tensor([True, False, True]))
    for p, q, r in zip(net.tensors(), plain.tensors(), before.tensors()):
        assert torch.equal(p[[0, 2]], q[[0, 2]])
        assert torch.equal(p[1], r[1])


def test_select_put_leaves_other_rows_bit_identical():
    net = random_net(5)
    before = net.clone()
    rows = np.array([1, 3])
    part = select(net, rows)
    gen = torch.Generator().manual_seed(3)
    step(part, torch.rand((2, 4, 28), generator=gen), torch.randint(0, 5, (2, 4), generator=gen),
             torch.rand((2, 4), generator=gen), 0.5)
    # select copies: the batch is untouched until put
    for p, q in zip(net.tensors(), before.tensors()):
        assert torch.equal(p, q)
    put(net, rows, part)
    for p, q, r in zip(net.tensors(), before.tensors(), part.tensors()):
        assert torch.equal(p[[0, 2, 4]], q[[0, 2, 4]])
        assert torch.equal(p[[1, 3]], r)
        assert not torch.equal(p[[1, 3]], q[[1, 3]])


def test_clone_is_independent():
    net = random_net(2)
    copy = net.clone()
    copy.w1 += 1.0
    assert not np.array_equal(copy.w1, net.w1)


def test_weights_are_64_byte_aligned_as_torch_tensors():
    # the torch path's MKL calls see the layout of torch-allocated tensors; the kernel does not care
    net = random_net(3)
    for made in (net, net.clone(), select(net, np.array([2, 0]))):
        for p in made.arrays():
            assert p.ctypes.data % 64 == 0 and p.flags.c_contiguous and p.dtype == np.float32
        for p, q in zip(made.tensors(), made.arrays()):
            assert p.data_ptr() == q.ctypes.data  # views, not copies


def test_init_qnet_shapes_bounds_and_keying():
    obs, hid = 28, 36
    net = init_qnet(np.array([5, 1, 5]), np.array([2, 0, 0]), obs, hid)
    shapes = [(3, obs, hid), (3, 1, hid), (3, hid, hid), (3, 1, hid), (3, hid, 5), (3, 1, 5)]
    fan_in = [obs, obs, hid, hid, hid, hid]
    for p, shape, fan in zip(net.tensors(), shapes, fan_in):
        assert p.dtype == torch.float32 and tuple(p.shape) == shape
        bound = 1 / math.sqrt(fan)  # torch.nn.Linear's: 1/sqrt(28) = 0.18898, 1/sqrt(36) = 1/6
        assert p.abs().max().item() <= bound
        assert p.abs().max().item() > 0.9 * bound  # the range is used, not a tiny scale
    # row b depends only on (seed, agent)
    alone = init_qnet(np.array([1]), np.array([0]), obs, hid)
    again = init_qnet(np.array([5, 1, 5]), np.array([2, 0, 0]), obs, hid)
    for p, q, r in zip(net.tensors(), alone.tensors(), again.tensors()):
        assert torch.equal(p[1:2], q)
        assert torch.equal(p, r)
        assert not torch.equal(p[0], p[2])  # same seed, other agent: other weights


def test_results_handed_out_are_not_reused_buffers():
    # forward() and sgd_step() keep per-input-shape buffers in the network; what they return must not be one
    net = random_net(2)
    gen = torch.Generator().manual_seed(5)
    x = torch.rand((2, 32, 28), generator=gen)
    a, y = torch.randint(0, 5, (2, 32), generator=gen), torch.rand((2, 32), generator=gen)
    q = forward(net, x)
    kept = q.clone()
    err = sgd_step(net, x, a.numpy(), y.numpy(), 0.5)
    kept_err = err.copy()
    forward(net, x + 1.0)
    sgd_step(net, x, a.numpy(), y.numpy(), 0.5)
    assert torch.equal(q, kept)
    assert np.array_equal(err, kept_err)


def test_repeated_steps_match_a_network_without_buffers():
    # the buffers are reused across steps; a fresh copy of the network (no buffers yet) takes the same step
    net = random_net(3)
    gen = torch.Generator().manual_seed(6)
    for _ in range(3):
        x = torch.rand((3, 32, 28), generator=gen)
        a, y = torch.randint(0, 5, (3, 32), generator=gen), torch.rand((3, 32), generator=gen)
        fresh = net.clone()
        step(net, x, a, y, 0.5)
        step(fresh, x, a, y, 0.5)
        for p, r in zip(net.tensors(), fresh.tensors()):
            assert torch.equal(p, r)
