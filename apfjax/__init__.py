"""apfjax: a JAX-vectorised batch planner for parameter sweeps of the adaptive
artificial potential field method (and the traditional Khatib field as a baseline)."""

import importlib

from apfjax.errors import InputError

__version__ = "0.1.0"

# Everything else is imported on first use (``apfjax.rollout`` imports JAX then), so that
# ``import apfjax`` and the command line's help and input errors take no JAX start-up.
_EXPORTS = {
    "METRIC_NAMES": "apfjax.metrics", "STATUS_NAMES": "apfjax.metrics", "NUMERIC_FIELDS": "apfjax.params",
    "Params": "apfjax.params", "RolloutResult": "apfjax.rollouts", "ScenarioBatch": "apfjax.scenarios",
    "Scenarios": "apfjax.scenarios", "ShortestPaths": "apfjax.tangent_graph", "enable_compilation_cache": "apfjax.compile_cache",
    "heading_table": "apfjax.potentials", "load_scenarios": "apfjax.scenarios", "paper_cases": "apfjax.generators",
    "rollout": "apfjax.rollouts", "save_scenarios": "apfjax.scenarios", "shortest_paths": "apfjax.tangent_graph",
    "simulate": "apfjax.planner", "simulate_batch": "apfjax.planner", "use_all_cores": "apfjax.devices",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_EXPORTS])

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
    "enable_compilation_cache",
    "heading_table",
    "load_scenarios",
    "paper_cases",
    "rollout",
    "save_scenarios",
    "shortest_paths",
    "simulate",
    "simulate_batch",
    "use_all_cores",
]
