"""The paper's Sec. 6 distributed algorithms as message passing on an array-based simulator.

- :mod:`.simulator`: synchronous rounds, message accounting, loss and faults.
- :mod:`.tree_algorithm`: Algorithm 1 (first estimate, eq. 20; K by non-tree edge agents).
- :mod:`.minimal_cycles`: Algorithm 2 (one agent per T-minimal cycle).
- :mod:`.step_c`: step C by Jacobi or Chebyshev relaxation between neighbours.
- :mod:`.run`: :func:`simulate`, one run with the counts of every stage.
"""
