"""``report.html``: a finished sweep as one self-contained page (no server, no network).

Sections: overview, interactive heatmaps, the summary as a sortable and filterable table,
distributions by outcome, a gallery of failed runs, comparisons (``apfjax compare``) and
where every file is. ``apfjax sweep`` writes it at its end; ``apfjax report DIR`` writes
it again from a finished run folder. :mod:`~apfjax.report.content` computes what it shows,
:mod:`~apfjax.report.gallery` draws the failed runs, :mod:`~apfjax.report.page` writes the
HTML (with ``page.js`` and ``page.css``), :mod:`~apfjax.report.assets` provides Vega's
scripts and :mod:`~apfjax.report.build` puts it together.
"""
