"""Monte Carlo campaigns: many SITL flights per policy with common random numbers, and their report.

The offline analysis layer: it starts ``dualnav-sim fly`` processes (each with its own companion)
and reads their output folders; it may use the pure mathematics of both sides (the posterior
Cramér-Rao bound of :mod:`companion.fisher`), while ``sim`` and ``companion`` never import each other.
"""
