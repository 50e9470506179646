"""Log-log slopes of a quantity against n, one per seed, with a confidence interval over the seeds.

The paper (Eq. 16-19) counts per step: experience sharing costs n broadcasts (Eq. 17: linear), action
advising adds ``p_ask n p_ans (n - 1)`` answers (Eq. 18: quadratic), KT-Hybrid is the first before its
switch and the second after (Eq. 19). Here a query is one message whatever the number of advisors (one
Zenoh get), so queries are predicted linear and replies quadratic; every broadcast and query reaches
n - 1 agents, so deliveries are predicted quadratic for both families.
"""

from __future__ import annotations

import math

import numpy as np

from launch.sweep.stats import mean_ci95

#: Predicted slope per quantity, and the equation it comes from (None: no prediction).
PREDICTED = {
    "sent_experience": (1.0, "Eq. 17: n broadcasts per step"),
    "sent_advice_query": (1.0, "one get per asking agent"),
    "sent_advice_reply": (2.0, "Eq. 18: p_ask n p_ans (n-1)"),
    "delivered_total": (2.0, "n - 1 receivers per broadcast or get"),
}


def _total(kinds: tuple[str, ...]) -> tuple[float | None, str]:
    """The slope of all transfer messages of a phase that sends ``kinds``: replies dominate (Eq. 18), else
    broadcasts (Eq. 17)."""
    if "advice_reply" in kinds:
        return 2.0, "Eq. 18"
    return (1.0, "Eq. 17") if kinds else (None, "")


def predicted(quantity: str, method: str, phase=None) -> tuple[float | None, str]:
    """The paper's slope for ``quantity`` of the registered ``method``; a method whose schedule switches is
    predicted by the phase of the window (``phase``, a :class:`~agent_node.methods.Phase`; Eq. 19)."""
    from agent_node.methods import spec_of

    if quantity != "sent_total":
        return PREDICTED.get(quantity, (None, ""))
    spec = spec_of(method)
    if not spec.schedule.switch:
        return _total(spec.sends())
    if phase is None:
        return None, "Eq. 19: Eq. 17 before E, Eq. 18 after"
    first = phase == spec.phases()[0]
    slope, eq = _total(spec.sends(phase))
    return slope, f"Eq. 19, {'before' if first else 'after'} E ({eq})"


def form_slope(power: float | None, ns) -> float | None:
    """The log-log slope the paper's form has over these ``ns``: ``n`` (power 1) or ``n (n - 1)`` (power 2, the
    pairs of Eq. 18 and the n - 1 receivers of a broadcast), whose slope over small n is above 2."""
    if power is None:
        return None
    return slope(ns, [n if power == 1 else n * (n - 1) for n in ns])


def slope(ns, ys) -> float | None:
    """Least-squares slope of log y against log n over the points with y > 0 (None with fewer than two)."""
    pts = [(math.log(n), math.log(y)) for n, y in zip(ns, ys) if y is not None and y > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


def slope_ci(per_seed: dict[int, dict[int, float | None]]) -> dict:
    """``per_seed[seed][n]`` -> the slope of every seed, their mean and its 95 % t-interval over the seeds."""
    slopes = {s: slope(sorted(v), [v[n] for n in sorted(v)]) for s, v in per_seed.items()}
    got = [x for x in slopes.values() if x is not None]
    return {"per_seed": slopes, "mean": float(np.mean(got)) if got else None, "ci95": mean_ci95(got),
            "seeds": len(got)}
