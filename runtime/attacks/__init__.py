"""Observation attacks (paper appendix D) in plain torch: untargeted, L-inf bounded, pixels kept in
[0, 1], the label the victim's own clean action, every random draw from the attack's own generator."""

from runtime.attacks.fgsm import FGSM
from runtime.attacks.jitter import Jitter
from runtime.attacks.pgd import PGD
from runtime.attacks.square import Square

__all__ = ["FGSM", "PGD", "Jitter", "Square"]
