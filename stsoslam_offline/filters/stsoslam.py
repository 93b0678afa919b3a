"""STSOSLAM: strong tracking, second-order central difference (square-root DD2) FastSLAM.

Dai, Li, Wang, Liang, "A novel STSOSLAM algorithm based on strong tracking second order central
difference Kalman filter", Robotics and Autonomous Systems 116 (2019) 114–125; DD2 after Nørgaard,
Poulsen & Ravn (2000), Automatica 36(11) 1627–1638; the strong tracking filter after Zhou & Frank.

Implements (paper numbering, clean forms in ALGORITHM §2–§4):
- eqs. 11–12: augmented state [x; v], S = blkdiag(S_k, chol Q) (S_k = 0 after sampling);
- eqs. 13–17: Stirling points (h = √3) and DD2 weights;
- eqs. 14–16: prediction, S_t|t−1 = triag([Y₁, Y₂]);
- eqs. 6–10, 22: strong tracking fading factor λ = clip(tr N / tr M, 1, λ_max) with
  N = V − β(R + P_zzᵐ), M = P_zzˣ, V carried per particle (per-observation scalar, eq. 10 with
  forgetting ρ), applied once per step as S_t|t−1 ← √λ S_t|t−1 before the proposal update;
- eqs. 18–21, 23–29: proposal update with the pose ⊕ landmark set (N = 5, 11 points), P_xz from
  the pose rows of the factor (eq. 21 with Sᵢ), square-root gain and factor update;
- eq. 36: importance weight N(ν; 0, S) before each update, S the faded innovation covariance;
- eqs. 30–35: landmark update with the sampled pose (N = 2, 5 points), square-root form;
  new landmarks μ = g(x, z), Σ the DD2 covariance of g(x, z + v).
Symbols: Q control noise (paper's Q), R observation noise (paper's R), S square-root factor of
the pose covariance P, Z₁ˣ/Z₁ᵐ (Z₂ˣ/Z₂ᵐ) first- (second-) order observation factors of the pose
and landmark directions, V the residual statistic, λ the fading factor.
"""
from __future__ import annotations

from stsoslam_offline.filters.framework import SigmaPointParticleFilter


class STSOSLAM(SigmaPointParticleFilter):
    """Square-root DD2 FastSLAM with strong tracking fading."""

    name = 'stsoslam'
    order = 2
    stf = True
