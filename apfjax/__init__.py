"""apfjax: a JAX-vectorised batch planner for parameter sweeps of the adaptive
artificial potential field method (and the traditional Khatib field as a baseline)."""

from apfjax.errors import InputError
from apfjax.generators import paper_cases
from apfjax.metrics import METRIC_NAMES, STATUS_NAMES
from apfjax.params import NUMERIC_FIELDS, Params
from apfjax.planner import simulate, simulate_batch
from apfjax.potentials import heading_table
from apfjax.rollouts import RolloutResult, rollout
from apfjax.scenarios import ScenarioBatch, Scenarios, load_scenarios, save_scenarios
from apfjax.tangent_graph import ShortestPaths, shortest_paths

__version__ = "0.1.0"

__all__ = [
    "InputError",
    "METRIC_NAMES",
    "NUMERIC_FIELDS",
    "Params",
    "RolloutResult",
    "STATUS_NAMES",
    "ScenarioBatch",
    "Scenarios",
    "ShortestPaths",
    "heading_table",
    "load_scenarios",
    "paper_cases",
    "rollout",
    "save_scenarios",
    "shortest_paths",
    "simulate",
    "simulate_batch",
]
