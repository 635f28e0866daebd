"""The void counts of FlowSim's arching rule (Castro et al. 2009, eq. 5), kept as voids move.

`void_count[(i * ny + j) * nz + k]` is the number of voids (void or air cells) among the 3 x 3
cells of level k centred on column (i, j); a cell's count C_v over its 3 x 3 x 2 block is the
sum of its own level's entry and the next level up. Whoever turns a cell into a void, or a void
into rock, updates the counts with `add_to_void_counts`.
"""

import numba


@numba.njit(cache=True, nogil=True)
def add_to_void_counts(void_count, nx, ny, nz, i, j, k, delta):
    """A cell (i, j, k) became void (delta 1) or rock (delta -1): update the void counts of
    the 3 x 3 cells round it at level k (the layout above)."""
    for ii in range(max(i - 1, 0), min(i + 2, nx)):
        for jj in range(max(j - 1, 0), min(j + 2, ny)):
            q = (ii * ny + jj) * nz + k
            void_count[q] = void_count[q] + delta
