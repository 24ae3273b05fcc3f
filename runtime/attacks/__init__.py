"""Observation attacks (paper appendix D) in plain torch: L-inf bounded, pixels kept in [0, 1]."""

from runtime.attacks.fgsm import FGSM

__all__ = ["FGSM"]
