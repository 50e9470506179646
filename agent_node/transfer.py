"""The equations of the transfer rules (docs/spec.md section 3), each once, on arrays over learners.

Nothing here knows how messages travel: the sweep engine calls these on whole
batches, an agent node on batches of one.
"""

from __future__ import annotations

import numpy as np

from agent_node.config import TransferConfig
from agent_node.policy import random_feasible
from protocol.constants import N_ACTIONS


# ------------------------------------------------------------ experience sharing
def scaled_q(q: np.ndarray, tau: np.ndarray, cfg: TransferConfig) -> np.ndarray:
    """Eq. 13, ``f(Q, tau)``; ``tau`` counts learning steps.

    "text" (default) is ``Q * (1 + exp(a - b tau)) = Q / sigmoid(b tau - a)``, large early and
    tending to Q, as the paper's text and Figure 5 describe; "printed" is the formula as printed,
    ``Q / (1 + exp(a - b tau))``, about Q/149 at the start.
    """
    g = 1.0 + np.exp(cfg.share_a - cfg.share_b * np.asarray(tau, dtype=np.float64))
    return q * g if cfg.scale_form == "text" else q / g


def mean_latest_q(slots: np.ndarray) -> np.ndarray:
    """Eq. 12, ``Qbar_-i``: mean of the latest Q heard from each other agent (B, n) -> (B,).

    A learner's own slot and the slots never heard from hold 0.
    """
    n = slots.shape[-1]
    return slots.sum(-1) / max(n - 1, 1)


def share_trigger(q: np.ndarray, tau: np.ndarray, slots: np.ndarray, cfg: TransferConfig) -> np.ndarray:
    """Eq. 11: broadcast the experience when ``f(Q_i, tau_i) > Qbar_-i`` (deterministic 0/1)."""
    return scaled_q(q, tau, cfg) > mean_latest_q(slots)


# --------------------------------------------------------------- action advising
def self_significance(q: np.ndarray, max_q: np.ndarray) -> np.ndarray:
    """``h = Q / M`` with ``M`` the largest own chosen Q so far, this one included; 0 where M is 0."""
    return np.divide(q, max_q, out=np.zeros_like(q, dtype=np.float64), where=max_q > 0)


def advisor_significance(q: np.ndarray, max_q: np.ndarray) -> np.ndarray:
    """An advisor's ``h_j = Q_j(o_i, a_ij) / max(M_j, Q_j(o_i, a_ij))`` (its ``M_j`` unchanged)."""
    return self_significance(q, np.maximum(max_q, q))


def advice_qualifies(l_i, h_i, l_j, h_j) -> np.ndarray:
    """Eq. 14: advice from j qualifies for i when ``l_i < l_j`` and ``h_i < h_j``."""
    return (np.asarray(l_i) < np.asarray(l_j)) & (np.asarray(h_i) < np.asarray(h_j))


def rank_advice(qualified: np.ndarray, l_j: np.ndarray, h_j: np.ndarray) -> np.ndarray:
    """Eq. 15 merge over advisors (B, K): index of the largest ``R_j = (l_j / max_k l_k) h_j``; -1 if none.

    The normaliser is common to every candidate, so the rank uses ``l_j * h_j``; ties go to the
    lowest column (the lowest agent id, when columns are ordered by id).
    """
    score = np.where(qualified, np.asarray(l_j, dtype=np.float64) * h_j, -np.inf)
    best = score.argmax(-1)
    return np.where(qualified.any(-1), best, -1)


def mutate_advice(action: np.ndarray, adopted: np.ndarray, mask: np.ndarray, u: np.ndarray, p: float) -> np.ndarray:
    """eTL: an adopted advice becomes a random feasible action when ``u[..., 0] < p`` (choice by ``u[..., 1]``)."""
    flip = adopted & (u[..., 0] < p)
    return np.where(flip, random_feasible(mask, u[..., 1]), action)


# ------------------------------------------------------------- AdHocTD/AdHocVisit
def adhoc_ask_probability(visits: np.ndarray, v_a: float) -> np.ndarray:
    """``P_ask = (1 + v_a) ** -sqrt(n(s))``: 1 for an unseen state."""
    return (1.0 + v_a) ** (-np.sqrt(np.asarray(visits, dtype=np.float64)))


def adhoc_visit_give_probability(visits: np.ndarray, v_b: float) -> np.ndarray:
    """AdHocVisit: ``P_give = 1 - (1 + v_b) ** -log2(n(s))``, 0 when n(s) = 0."""
    n = np.asarray(visits, dtype=np.float64)
    return np.where(n > 0, 1.0 - (1.0 + v_b) ** (-np.log2(np.maximum(n, 1.0))), 0.0)


def adhoc_td_give_probability(visits: np.ndarray, q: np.ndarray, mask: np.ndarray, v_b: float) -> np.ndarray:
    """AdHocTD: ``P_give = 1 - (1 + v_b) ** (-sqrt(n(s)) |max_a Q - min_a Q|)`` over feasible a; 0 when n(s) = 0."""
    n = np.asarray(visits, dtype=np.float64)
    q64 = q.astype(np.float64)
    spread = np.where(mask, q64, -np.inf).max(-1) - np.where(mask, q64, np.inf).min(-1)
    spread = np.where(mask.any(-1), spread, 0.0)
    return np.where(n > 0, 1.0 - (1.0 + v_b) ** (-np.sqrt(n) * np.abs(spread)), 0.0)


def majority_vote(actions: np.ndarray, valid: np.ndarray, n_actions: int = N_ACTIONS) -> np.ndarray:
    """Most frequent action among the valid answers (B, K), ties to the lowest action; -1 if none."""
    votes = (valid[..., None] & (actions[..., None] == np.arange(n_actions))).sum(-2)
    return np.where(valid.any(-1), votes.argmax(-1), -1)
