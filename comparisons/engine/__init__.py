"""The benchmark engine: benchmarks and strategies as data, one task graph, typed rows, the suite.

Modules, bottom-up (none imports one above it): ``benchmark`` (:class:`Benchmark`,
:class:`BenchmarkSource`), ``cstr`` (the paper's table) and ``registry`` (:data:`BENCHMARKS`),
``targets`` (a name or ``file.py:function`` to a benchmark; a worker's source back to one),
``tasks`` (:class:`LearnTask`, the learning and the simulation of a row), ``strategies``
(:class:`Strategy`, the default set, the peers' rows), ``scheduler`` (the task graph on a local
pool or dask), ``rows`` (:class:`ComparisonRow`, the column list), ``outputs`` (files, figure,
aggregates), ``api`` (:func:`compare`), ``sweep`` (one benchmark over seeds), ``suite``
(``kncontrol suite``), ``cli`` (what ``kncontrol compare`` and ``kncontrol suite`` call) and
``cache`` (the artefact cache).
"""
