"""Graph families on which every SO(2) method must recover noise-free yaws exactly."""

from synth.graphs import (
    complete_graph,
    grid3d,
    grid_with_holes,
    hexagonal_lattice,
    random_geometric,
    ring,
    square_grid,
    triangular_lattice,
)

#: name -> callable(rng) returning a graph topology of ``synth.graphs``.
FAMILIES = {
    "grid": lambda rng: square_grid(n=8),
    "grid-holes": lambda rng: grid_with_holes(n=10),
    "triangular": lambda rng: triangular_lattice(n=7),
    "hexagonal": lambda rng: hexagonal_lattice(rows=6, cols=8),
    "complete": lambda rng: complete_graph(n=9),
    "rgg": lambda rng: random_geometric(n=200, rng=rng),
    "grid3d": lambda rng: grid3d(n=4),
    "ring": lambda rng: ring(n=12),
}
