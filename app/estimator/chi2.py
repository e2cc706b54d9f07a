"""Chi-square tail probabilities and quantiles for the innovation gates (no scipy at run time).

P(k/2, x/2) by its series below x = k + 2 and Q by Lentz's continued fraction above
(Numerical Recipes §6.2); the quantile by bisection on log Q, good to 1e-10 relative.
"""

from __future__ import annotations

import math


def _gamma_p_series(a: float, x: float) -> float:
    term = 1.0 / a
    total = term
    n = a
    for _ in range(10_000):
        n += 1.0
        term *= x / n
        total += term
        if abs(term) < abs(total) * 1e-16:
            break
    return total * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _gamma_q_cf(a: float, x: float) -> float:
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return h * math.exp(-x + a * math.log(x) - math.lgamma(a))


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X ~ chi-square with ``dof`` degrees of freedom."""
    if x <= 0.0:
        return 1.0
    a, hx = 0.5 * dof, 0.5 * x
    if hx < a + 1.0:
        return 1.0 - _gamma_p_series(a, hx)
    return _gamma_q_cf(a, hx)


def chi2_quantile(p: float, dof: int) -> float:
    """x with P(X <= x) = p for X ~ chi-square(dof); 0 < p < 1."""
    if not 0.0 < p < 1.0 or dof < 1:
        raise ValueError(f"need 0 < p < 1 and dof >= 1, got p={p}, dof={dof}")
    tail = 1.0 - p
    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while chi2_sf(hi, dof) > tail:
        hi *= 2.0
    log_tail = math.log(tail)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        q = chi2_sf(mid, dof)
        if q <= 0.0 or math.log(q) < log_tail:
            hi = mid
        else:
            lo = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


def gate_nis(gate_sigma: float, dof: int) -> float:
    """NIS threshold with the tail probability of a ``gate_sigma`` two-sided 1-D gate."""
    p = math.erf(gate_sigma / math.sqrt(2.0))
    if p >= 1.0:
        return math.inf
    return chi2_quantile(p, dof)
