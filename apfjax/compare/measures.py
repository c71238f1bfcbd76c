"""What apfjax compare compares: the outcomes (a 0/1 per run) and the per-run metrics of
the results table, which way each is better, and how each is named when printed."""

from __future__ import annotations

from apfjax.metrics import DERIVED_METRICS, METRIC_KINDS, STATUS_NAMES

OUTCOMES = STATUS_NAMES  # ("reached", "collided", "timeout"): the measures compared by default
# Per-run metrics of results.parquet that compare reads (the status is the outcomes).
METRICS = tuple(n for n, kind in METRIC_KINDS.items() if kind != "code") + DERIVED_METRICS + ("optimality", "barn_score")
# Which way is better, for the colours (blue: A better) and for --best.
LOWER_IS_BETTER = {"collided", "timeout", "steps", "time", "path_length", "path_ratio", "optimality", "stall_events", "final_distance",
                   "turning", "max_cut", "cut_steps"}
RATE_NAMES = {"reached": "success rate", "collided": "collision rate", "timeout": "timeout rate"}


def is_outcome(measure: str) -> bool:
    return measure in OUTCOMES



def higher_is_better(measure: str) -> bool:
    return measure not in LOWER_IS_BETTER



def measure_label(measure: str) -> str:
    """"success rate", "collision rate", "timeout rate", or "median steps"."""
    return RATE_NAMES[measure] if is_outcome(measure) else f"median {measure}"

