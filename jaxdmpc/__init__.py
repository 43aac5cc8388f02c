"""jaxdmpc: Distributed MPC for humanoid postural stability (Ibanez, Bidaud, Padois) on JAX."""

from . import baselines as baselines
from . import objectives as objectives
from . import planners as planners
from . import preview as preview
from .dual_decomposition import DMPCSolution as DMPCSolution
from .dual_decomposition import DMPCState as DMPCState
from .dual_decomposition import solve as solve
from .dual_decomposition import solve_jit as solve_jit
from .dual_decomposition import warm_start as warm_start
from .errors import ConfigError as ConfigError
from .errors import JaxdmpcError as JaxdmpcError
from .errors import SolverError as SolverError
from .errors import StateError as StateError
from .problem import DMPCConfig as DMPCConfig
from .problem import PreviewProblem as PreviewProblem
from .problem import Weights as Weights
from .problem import default_weights as default_weights
from .problem import make_problem as make_problem
from .problem import validate_problem as validate_problem

__version__ = "0.1.0"
