"""Investigations: each script measures what one docs page states, and is named after it.

``formulation_check`` (``docs/concepts/recursion.md``: what ``formulation="auto"`` measures),
``blas_spread`` (``docs/studies/blas_spread.md``: the table's rows across BLAS kernels) and
``lifted_recursion`` (``docs/studies/compare.md``: why the lifted open-loop rows fail on some seeds).
Run each as ``python comparisons/investigations/NAME.py``.
"""
