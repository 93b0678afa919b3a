"""CDFastSLAM: FastSLAM 2.0 with first-order central-difference (DD1) proposal and landmarks.

The central-difference comparison filter of Dai, Li, Wang, Liang, "A novel STSOSLAM algorithm
based on strong tracking second order central difference Kalman filter", Robotics and Autonomous
Systems 116 (2019) 114–125, with the DD1 moments of Nørgaard, Poulsen & Ravn (2000), Automatica
36(11) 1627–1638. ALGORITHM §1 note 1: the paper says "EKF and CDKF can only achieve the first
order Taylor accuracy", hence DD1 by default; ``filter.cd_order = 2`` gives the van der Merwe-style
CDKF (DD2 moments) instead — results must say which order they used (``CDFastSLAM.order``).

Implements eqs. 11–16 (augmented prediction, ȳ = f(x̄) and Y₁ for DD1), eqs. 18–21 and 26–29
(proposal update with the pose ⊕ landmark sigma set, square-root form), eq. 36 (weight before each
update), eqs. 30–35 (landmark update, N = 2) and landmark initialisation — the same square-root
machinery as STSOSLAM (``framework.SigmaPointParticleFilter``) without the fading factor,
including the stacked proposal fold (``filter.proposal_fold = 'stacked'``: one update with all of
the step's observations, ``sigma_points.stacked_solve``).
Symbols: Q control noise, R observation noise, S pose square-root factor (P = S Sᵀ),
Z₁/Z₂ first/second-order observation factors, K gain.
"""
from __future__ import annotations

from stsoslam_offline.filters.framework import SigmaPointParticleFilter


class CDFastSLAM(SigmaPointParticleFilter):
    """Central-difference FastSLAM (DD1 by default; ``cd_order`` 1 or 2)."""

    name = 'cdfastslam'

    def __init__(self, cfg, motion_model, observation_models=None) -> None:
        super().__init__(cfg, motion_model, observation_models)
        self.order = int(cfg.cd_order)
