"""Paired comparisons of two settings: ``apfjax compare``.

"Does adaptation beat the traditional field, and does the restore rule matter?" is a
paired question: the same scenes, one setting changed. Two forms:

* ``compare(DIR, axis=AXIS, values=(A, B))``: within one finished sweep, the runs at
  ``AXIS = A`` against those at ``AXIS = B``;
* ``compare(DIR_A, DIR_B)``: the runs of one finished sweep against another's over the
  same scenarios (same names in the same order and, where both folders hold the
  shortest-path reference, the same scenes).

The modules, each imported by name (this package re-exports nothing):

* :mod:`apfjax.compare.measures`: the outcomes and per-run metrics compared, which way is
  better, their printed names;
* :mod:`apfjax.compare.columns`: the parameter columns of matched settings (a value as
  printed, value order, the columns that vary or are constant);
* :mod:`apfjax.compare.reading`: a finished run folder read for comparing (:class:`Run`),
  the same-scenarios check;
* :mod:`apfjax.compare.matching`: A's and B's runs (:class:`Sides`), what is matched with
  what, and best against best's split of the scenes and choice of settings;
* :mod:`apfjax.compare.statistics`: :func:`compare`, the :class:`Comparison` it builds and
  the paired statistics of its rows;
* :mod:`apfjax.compare.figures`: the difference heatmaps, laid out and drawn;
* :mod:`apfjax.compare.writing`: ``compare.csv`` and the figures written into a folder, the
  run folder's manifest and lock, the marker of an out folder outside any run folder;
* :mod:`apfjax.compare.text`: the printed summary (:func:`format_report`);
* :mod:`apfjax.compare.command`: the command, :func:`run_compare`.
"""
