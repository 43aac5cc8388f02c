"""Known problem instances shared by the tests (one place, STYLE.md point 8)."""

from jaxdmpc.benchmarks.states import PUSHES, walking_problem, walking_reference

__all__ = ["PUSHES", "walking_problem", "walking_reference"]
