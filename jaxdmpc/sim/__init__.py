"""Full-body simulation of the iCub in MuJoCo / MJX (the plant of the closed loop).

The robot lives in :mod:`jaxdmpc.sim.icub`. This package imports nothing at import time, so
that ``import jaxdmpc`` stays cheap on machines that never simulate the full robot.
"""
