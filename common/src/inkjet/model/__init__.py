"""The paper's graph model (§III) and the grid it lives on: nodes and pitches, droplets and
their library, the printing path, parts, drop levels, the flow model and its sweeps, and
the tiles, halos and regions the grid is split into."""
