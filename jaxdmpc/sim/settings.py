"""Settings of the MJX simulation and the closed loop's timing (the ``[sim]`` config section)."""

from __future__ import annotations

import dataclasses

from ..errors import ConfigError, check_real
from .icub import DEFAULT_ROBOT, available_robots

PLANNER_STATES = ("measured", "planned")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """The MJX simulation and the closed loop's timing (static).

    Attributes:
      robot: an ``icub-models`` robot name.
      physics_dt: physics and whole-body-controller period, s (> 0).
      planner_period: planner period, s; a whole multiple of ``physics_dt``.
      lift_height: swing-foot lift, m (>= 0).
      fall_height_ratio: a fall is the CoM below this share of its nominal height, in (0, 1).
      fall_tilt: ... or the torso tilted by more than this, rad (> 0).
      safe_kp, safe_kd: joint PD of the safe mode, N·m/rad and N·m·s/rad.
      planner_state: where the DMPC and the linear MPC start each plan: ``"measured"`` (the
        robot's CoM, height and torso positions and velocities, the running plan's
        accelerations) or ``"planned"`` (the running plan's end state, as a pattern
        generator; only the whole-body controller's feedback sees the robot). ZMP preview
        always runs on its own cart-table state.
      plan_after_fall: whether the DMPC keeps solving once the robot has fallen (or the
        rollout stopped). Every metric is of the survival span (:mod:`jaxdmpc.metrics`), so
        those solves are never read; but a falling robot's plan runs to ``dmpc.max_iter``
        each period, and under ``vmap`` the batch's ``while_loop`` waits for it. False (the
        default): from the first planner period that starts fallen the solve does no
        iteration and the plan is the warm start's (the last solve's jerks from the new measured
        state; the WBC and the physics run on).
        Measured on the 16 walks of ``experiments/closed_loop_dmpc_iterations.py`` (11 fell):
        a batched period executes 21.5 DMPC iterations a walk against 41.6.
    """

    robot: str = DEFAULT_ROBOT
    physics_dt: float = 0.002
    planner_period: float = 0.01
    lift_height: float = 0.03
    fall_height_ratio: float = 0.7
    fall_tilt: float = 0.7
    safe_kp: float = 100.0
    safe_kd: float = 5.0
    planner_state: str = "measured"
    plan_after_fall: bool = False

    def __post_init__(self):
        robots = available_robots()
        if self.robot not in robots:
            raise ConfigError("sim.robot", self.robot, f"one of {', '.join(robots)}")
        if not isinstance(self.plan_after_fall, bool):
            raise ConfigError("sim.plan_after_fall", self.plan_after_fall, "true or false")
        if self.planner_state not in PLANNER_STATES:
            raise ConfigError(
                "sim.planner_state",
                self.planner_state,
                "one of " + ", ".join(map(repr, PLANNER_STATES)),
            )
        for name in ("physics_dt", "planner_period", "fall_tilt", "safe_kp", "safe_kd"):
            check_real(f"sim.{name}", getattr(self, name), 0.0, what="a finite number")
        check_real(
            "sim.lift_height", self.lift_height, 0.0, low_open=False, what="a height", unit="m"
        )
        check_real("sim.fall_height_ratio", self.fall_height_ratio, 0.0, 1.0, what="a ratio")
        ratio = self.planner_period / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                "sim.planner_period",
                self.planner_period,
                f"a whole multiple (>= 1) of sim.physics_dt = {self.physics_dt} s",
            )

    @property
    def substeps(self) -> int:
        """Physics steps per planner period."""
        return int(round(self.planner_period / self.physics_dt))
