"""The voids round each cell that FlowSim's arching rule counts (Castro et al. 2009, eq. 5),
kept as voids move.

`void_count[(i * ny + j) * nz + k]` (uint16, `COUNT_DTYPE`) is a 9-bit mask of the 3 x 3
cells of level k centred on column (i, j): bit b is set when the cell at offset
(b // 3 - 1, b % 3 - 1) in (i, j) is a void or air; cells outside the grid are never set.
The number of voids among them is the mask's popcount (`POPCOUNT9`), and a cell's count C_v
over its 3 x 3 x 2 block is that of its own level's mask plus the next level up's. The walk
keeps masks rather than bare counts so that, when a move may have freed stalled voids
round it, the masks already say which of the cells round it are voids, and only those are
examined (the bits in order, `LOWEST_BIT9`). Whoever turns a cell into a void, or a void
into rock, updates them with `add_to_void_counts`.
"""

import numba
import numpy as np

COUNT_DTYPE = np.uint16
# the number of bits set in a 9-bit mask, and the index of its lowest set bit (0 for none)
POPCOUNT9 = np.array([bin(m).count("1") for m in range(512)], np.int64)
LOWEST_BIT9 = np.array([((m & -m).bit_length() - 1) if m else 0 for m in range(512)], np.int64)


@numba.njit(cache=True, nogil=True)
def add_to_void_counts(void_count, nx, ny, nz, i, j, k, delta):
    """A cell (i, j, k) became void (delta 1) or rock (delta -1): update the masks of the
    3 x 3 cells round it at level k (the layout above)."""
    for ii in range(max(i - 1, 0), min(i + 2, nx)):
        for jj in range(max(j - 1, 0), min(j + 2, ny)):
            q = (ii * ny + jj) * nz + k
            bit = np.uint16(1 << ((i - ii + 1) * 3 + (j - jj + 1)))
            if delta > 0:
                void_count[q] = void_count[q] | bit
            else:
                void_count[q] = void_count[q] & ~bit
