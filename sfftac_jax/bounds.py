"""Settling-time bounds of fixed-time stability: the paper's T_max (eq. 54) and the least bound T*.

Both bound the time for V' <= -a V^p - b V^q (0 < p < 1 < q) to bring V to zero, whatever V(0):

- Lemma 1 / eq. (13): T <= 1 / (a (1 - p)) + 1 / (b (q - 1)).
- The least upper bound (Aldana-Lopez et al., 2019), reached as V(0) -> inf:
  T* = Gamma(m_p) Gamma(m_q) / (a (q - p)) (a / b)^m_p, m_p = (1 - p) / (q - p), m_q = (q - 1) / (q - p).

For SFFTAC the proof ends with V3' <= -mu1 V3^rho1 - mu2 V3^rho2 + vartheta2 (eq. 52); outside the
residual set (53) this gives V3' <= -zeta (mu1 V3^rho1 + mu2 V3^rho2) for a chosen 0 < zeta < 1, so
a = zeta mu1, b = zeta mu2. The printed eq. (54) has both denominators negative; the signs here
are those of Lemma 1 (docs/equations.md). These are bounds on reaching the residual set of V3, not on
entering a 0.01 rad band, and they ignore input saturation.
"""

import math
from typing import NamedTuple

import jax.numpy as jnp

from .gains import METADATA_KEY, SFFTACGains, gains_to_dict

DEFAULT_ZETA = 0.5
"""zeta of eq. (53)-(54) at which every output reports T_max and T* (beside their zeta -> 1 limits)."""


class FixedTimeRates(NamedTuple):
    """The exponents and rates of eq. (52): V3' <= -mu1 V3^rho1 - mu2 V3^rho2 + vartheta2."""

    rho1: float
    rho2: float
    mu1: float
    mu2: float


def lemma1_bound(a: float, b: float, p: float, q: float) -> float:
    """1 / (a (1 - p)) + 1 / (b (q - 1)), the settling-time bound of Lemma 1 (eq. 13)."""
    _check_rates(a, b, p, q)
    return 1.0 / (a * (1.0 - p)) + 1.0 / (b * (q - 1.0))


def least_bound(a: float, b: float, p: float, q: float) -> float:
    """T* = Gamma(m_p) Gamma(m_q) / (a (q - p)) (a / b)^m_p: the supremum over V(0) of the time
    V' = -a V^p - b V^q takes to reach V = 0."""
    _check_rates(a, b, p, q)
    m_p = (1.0 - p) / (q - p)
    m_q = (q - 1.0) / (q - p)
    return math.gamma(m_p) * math.gamma(m_q) / (a * (q - p)) * (a / b) ** m_p


def _check_rates(a, b, p, q) -> None:
    if not (a > 0 and b > 0 and 0 < p < 1 < q):
        raise ValueError(f"need a, b > 0 and 0 < p < 1 < q, got a={a}, b={b}, p={p}, q={q}")


def fixed_time_rates(gains: SFFTACGains, n: int = 2) -> FixedTimeRates:
    """rho1, rho2, mu1, mu2 of eq. (52) for an n-joint arm, as Python floats.

    mu1 = min(lbar2, c3^rho1), mu2 = min(lbar3, c4 g2 / (c2 (1 + g2)) (2 c2)^rho2), with
    lbar2 = min(2^rho1 k2, 2^rho1 l2) (eq. 30, 44) and
    lbar3 = min(n^((1-g2)/2) 2^rho2 k3, n^((1-g2)/2) 2^rho2 l3). The paper's "c" in mu2 is c4.
    """
    return FixedTimeRates(*(float(x) for x in fixed_time_rates_array(gains, n)))


def fixed_time_rates_array(gains: SFFTACGains, n: int = 2) -> FixedTimeRates:
    """`fixed_time_rates` in jnp: traceable, so T_max can be differentiated with respect to the gains.

    jnp.minimum sends the whole gradient to the smaller argument (half to each at a tie), so the
    gradient of mu1 or mu2 is that of its active branch: exact wherever the min is not a tie.
    """
    g = gains
    rho1 = (1.0 + g.gamma1) / 2.0
    rho2 = (1.0 + g.gamma2) / 2.0
    n_factor = float(n) ** ((1.0 - g.gamma2) / 2.0)
    kbar2 = 2.0**rho1 * g.k2  # eq. (30)
    kbar3 = n_factor * 2.0**rho2 * g.k3
    lbar2 = jnp.minimum(kbar2, g.lambda2 * 2.0**rho1)  # eq. (44)
    lbar3 = jnp.minimum(kbar3, g.lambda3 * 2.0**rho2 * n_factor)
    mu1 = jnp.minimum(lbar2, jnp.asarray(g.c3) ** rho1)  # eq. (52)
    mu2 = jnp.minimum(lbar3, g.c4 * g.gamma2 / (g.c2 * (1.0 + g.gamma2)) * (2.0 * g.c2) ** rho2)
    return FixedTimeRates(rho1=rho1, rho2=rho2, mu1=mu1, mu2=mu2)


def t_max_branches(gains: SFFTACGains, zeta: float, n: int = 2):
    """(3, 3) array: T_max of eq. (54) with mu1 replaced by the i-th argument of its min (kbar2, lambda2's
    term, c3^rho1) and mu2 by the j-th of its (kbar3, lambda3's term, the c4 term). T_max falls as mu1 and
    mu2 grow, so T_max = the max of the nine, each a smooth function of the gains: T_max <= B is the
    intersection of nine smooth constraints, which is how the tuner keeps it (tuning/certificate.py)."""
    g = gains
    rho1 = (1.0 + g.gamma1) / 2.0
    rho2 = (1.0 + g.gamma2) / 2.0
    n_factor = float(n) ** ((1.0 - g.gamma2) / 2.0)
    mu1 = jnp.stack([2.0**rho1 * g.k2, g.lambda2 * 2.0**rho1, jnp.asarray(g.c3) ** rho1])
    mu2 = jnp.stack([
        n_factor * 2.0**rho2 * g.k3,
        g.lambda3 * 2.0**rho2 * n_factor,
        g.c4 * g.gamma2 / (g.c2 * (1.0 + g.gamma2)) * (2.0 * g.c2) ** rho2,
    ])  # fmt: skip
    return 1.0 / (zeta * mu1[:, None] * (1.0 - rho1)) + 1.0 / (zeta * mu2[None, :] * (rho2 - 1.0))


def t_max_array(gains: SFFTACGains, zeta: float, n: int = 2):
    """T_max of eq. (54) in jnp (traceable, differentiable; no admissibility check: use `t_max`)."""
    r = fixed_time_rates_array(gains, n)
    return 1.0 / (zeta * r.mu1 * (1.0 - r.rho1)) + 1.0 / (zeta * r.mu2 * (r.rho2 - 1.0))


def t_max(gains: SFFTACGains, zeta: float, n: int = 2) -> float:
    """T_max of eq. (54), signs fixed: 1 / (mu1 zeta (1 - rho1)) + 1 / (mu2 zeta (rho2 - 1))."""
    r = fixed_time_rates(gains, n)
    return lemma1_bound(zeta * r.mu1, zeta * r.mu2, r.rho1, r.rho2)


def t_star(gains: SFFTACGains, zeta: float, n: int = 2) -> float:
    """The least bound T* for the same inequality V3' <= -zeta (mu1 V3^rho1 + mu2 V3^rho2)."""
    r = fixed_time_rates(gains, n)
    return least_bound(zeta * r.mu1, zeta * r.mu2, r.rho1, r.rho2)


def check_zeta(zeta: float) -> float:
    """zeta of eq. (53)-(54) must lie in (0, 1)."""
    if not 0.0 < zeta < 1.0:
        raise ValueError(f"zeta must lie in (0, 1), got {zeta}")
    return zeta


def bounds_summary(gains: SFFTACGains, zeta: float, n: int = 2) -> dict[str, float]:
    """The bound fields of summary.json: rates, T_max and T* at zeta and their limits as zeta -> 1."""
    check_zeta(zeta)
    r = fixed_time_rates(gains, n)
    return {
        "zeta": zeta,
        **r._asdict(),
        "T_max": t_max(gains, zeta, n),
        "T_star": t_star(gains, zeta, n),
        "T_max_zeta_to_1": lemma1_bound(r.mu1, r.mu2, r.rho1, r.rho2),
        "T_star_zeta_to_1": least_bound(r.mu1, r.mu2, r.rho1, r.rho2),
    }


def certificate_line(b: dict) -> str:
    """One sentence naming the certified bounds of a `bounds_summary` (for Markdown and terminal output)."""
    return (
        f"Certified settling-time bound of the SFFTAC gains (eq. 54): T_max = {b['T_max']:.3g} s and least bound "
        f"T* = {b['T_star']:.3g} s at zeta = {b['zeta']:g}; {b['T_max_zeta_to_1']:.3g} s and "
        f"{b['T_star_zeta_to_1']:.3g} s as zeta -> 1."
    )


def gains_with_certificate(gains: SFFTACGains, zeta: float = DEFAULT_ZETA, n: int = 2) -> dict:
    """The gains JSON object with its certificate: every gain, and under "certificate" the
    `bounds_summary` of those gains (T_max and T* at zeta and as zeta -> 1)."""
    return {**gains_to_dict(gains), METADATA_KEY: bounds_summary(gains, zeta, n)}
