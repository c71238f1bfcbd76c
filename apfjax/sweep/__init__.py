"""Sweeps: TOML sweep files, chunked resumable execution, results, summary, heatmaps.

:mod:`~apfjax.sweep.spec` reads a sweep file (:func:`~apfjax.sweep.spec.load_sweep`),
:mod:`~apfjax.sweep.bundled` finds the sweep files shipped with apfjax and
:mod:`~apfjax.sweep.runner` runs a sweep into a folder (:func:`~apfjax.sweep.runner.run_sweep`).
"""
