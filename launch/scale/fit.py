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

#: The predicted slope of deliveries, and where it comes from: every broadcast and get reaches n - 1 agents.
DELIVERIES = (2.0, "n - 1 receivers per broadcast or get")


def _total(growth: dict[str, tuple[float, str]]) -> tuple[float | None, str]:
    """The slope of all transfer messages of a phase whose kinds grow as ``growth`` says: the fastest kind's (its
    source's equation)."""
    if not growth:
        return None, ""
    power, source = max(growth.values(), key=lambda g: g[0])
    return power, source.split(":")[0]


def predicted(quantity: str, method: str, phase=None) -> tuple[float | None, str]:
    """The slope for ``quantity`` of the registered ``method``, from the growth its rules declare
    (:meth:`~agent_node.methods.MethodSpec.growth`); a method whose schedule switches is predicted by the phase of
    the window (``phase``, a :class:`~agent_node.methods.Phase`; Eq. 19)."""
    from agent_node.methods import spec_of

    spec = spec_of(method)
    if quantity == "delivered_total":
        return DELIVERIES if spec.sends() else (None, "")
    if quantity != "sent_total":
        return spec.growth().get(quantity.removeprefix("sent_"), (None, ""))
    if not spec.schedule.switch:
        return _total(spec.growth())
    if phase is None:
        return None, "Eq. 19: Eq. 17 before E, Eq. 18 after"
    first = phase == spec.phases()[0]
    slope, eq = _total(spec.growth(phase))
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
