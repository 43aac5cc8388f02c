"""Baseline planners: ZMP Preview Control (Kajita 2003) and the linear MPC of Wieber 2006,
unconstrained (the paper's baseline) and with the ZMP constrained to the support."""

from . import constrained_mpc as constrained_mpc
from . import linear_mpc as linear_mpc
from . import zmp_preview as zmp_preview
