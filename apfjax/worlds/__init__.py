"""Benchmark worlds shipped with apfjax: the 300 static BARN worlds (:mod:`apfjax.worlds.barn`)."""
