"""Baseline planners the paper compares against: ZMP Preview Control and linear MPC."""

from . import linear_mpc as linear_mpc
from . import zmp_preview as zmp_preview
