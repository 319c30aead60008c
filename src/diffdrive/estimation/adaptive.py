"""Adaptive measurement noise: the filter's R learnt from its own innovations while it runs, as
compiled kernels on one member's numbers.

A consistent filter's innovation y = z − ẑ of a reading has the covariance S = H P⁻ Hᵀ + R
(the UKF's Σ W_c (Z − ẑ)(Z − ẑ)ᵀ + R, the predicted reading's covariance plus the reading's),
so y yᵀ − (S − R) is an unbiased sample of R. Sage & Husa's (1969) estimator averages these
samples with the fading-memory weights of a forgetting factor 0 < b < 1:

    R̂_k = (1 − d_k) R̂_{k−1} + d_k (y_k y_kᵀ − H P⁻_k Hᵀ),   d_k = (1 − b) / (1 − b^{k+1}),

k = 0, 1, … the readings so far: R̂_k is the mean of all the samples, sample j weighted by
b^{k−j} (normalised), so that the first readings are learnt from at once and the estimate then
forgets with a memory of about 1/(1 − b) readings. It is the innovation-based estimate of
Mohamed & Schwarz (1999), R̂ = Ĉ_y − H P⁻ Hᵀ, with their window mean Ĉ_y of the last M
innovations' y yᵀ replaced by the fading mean: one number a component to keep instead of a
window of M. Only the diagonal is learnt (the loop's R is diagonal).

The loop keeps, per member and sensor component, the **scale** s of the prior R⁰ (the σ's
the scenario gives, s = 1 at the start), R = s R⁰, and runs the recursion on
R̂ / R⁰ with the sample (y_a² − (S_aa − R_aa)) / R⁰_aa = s (y_a² − S_aa + R_aa) / R_aa: for a
constant σ exactly the recursion above, for a σ that depends on the reading (a range beam's
σ(ρ̂), a landmark's range) the same estimate of the factor that multiplies R⁰(ẑ). A prior
worth n₀ readings enters as the index starting at n₀ (d_k = (1 − b)/(1 − b^{k+1+n₀}): the
weighted mean of the samples and n₀ copies of the prior before them). A sample may be
negative (y_a² below the predicted spread); s is clipped to [f_lo², f_hi²] after each
reading, so that R stays positive and bounded (f the floor and ceiling factors on σ).
"""

from __future__ import annotations

from diffdrive._jit import kernel


@kernel
def sage_husa_step(s: float, w: float, b: float, sample: float, lo: float,
                   hi: float) -> tuple[float, float]:
    """One reading of the fading-memory Sage–Husa estimate: with w = b^k the weight of the
    readings so far (1 at the start, b^{n₀} with a prior worth n₀ readings), w ← b w,
    d = (1 − b)/(1 − w), s ← clip((1 − d) s + d ``sample``, lo, hi). Returns (s, w)."""
    w = w * b
    d = (1.0 - b) / (1.0 - w)
    s = (1.0 - d) * s + d * sample
    return min(max(s, lo), hi), w


@kernel
def scale_sample(s: float, y: float, S: float, R: float) -> float:
    """A reading's sample of the scale s of R = s R⁰ (one component): the innovation-based
    sample of R, y² − (S − R), over R⁰ = R / s."""
    return s * (y * y - S + R) / R
