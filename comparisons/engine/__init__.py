"""The benchmark engine: benchmarks and strategies as data, one task graph, typed rows, the suite.

Modules: ``benchmark`` (:class:`Benchmark`, file targets), ``registry`` (:data:`BENCHMARKS`),
``cstr`` (the paper's table), ``strategies`` (:class:`Strategy`, the default set, the peers'
rows), ``tasks`` (:class:`LearnTask`, the learning and the simulation of a row),
``scheduler`` (the task graph on a local pool or dask), ``rows`` (:class:`ComparisonRow`, the
column list), ``api`` (:func:`compare`), ``outputs`` (files, figure, seed sweep), ``suite``
(``kncontrol suite``) and ``cli`` (what ``kncontrol compare`` and ``kncontrol suite`` call).
"""
