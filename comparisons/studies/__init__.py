"""Reproductions of the paper's studies; each module has ``run(out, seed, m, figures)``."""
