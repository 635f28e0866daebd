"""Counter-based random streams for compiled code: SplitMix64 seeds a stream from (run seed, a, b),
xorshift64* (Vigna 2016) draws from it. Every random number of a run comes from a stream keyed
by what it is for, so two configurations share their random numbers draw for draw (common
random numbers) and results never depend on the order work is done in."""

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def splitmix64(x):
    x = x + np.uint64(0x9E3779B97F4A7C15)
    z = x
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@numba.njit(cache=True)
def stream_state(seed, a, b):
    """Counter-based stream seed for (seed, a, b); never zero."""
    s = splitmix64(splitmix64(splitmix64(np.uint64(seed)) ^ np.uint64(a)) ^ np.uint64(b))
    if s == np.uint64(0):
        s = np.uint64(0x9E3779B97F4A7C15)
    return s


@numba.njit(cache=True, inline="always")
def next_uniform(s):
    """xorshift64*: advance state `s`, return (state, u) with u uniform in [0, 1)."""
    s ^= s >> np.uint64(12)
    s ^= s << np.uint64(25)
    s ^= s >> np.uint64(27)
    r = s * np.uint64(0x2545F4914F6CDD1D)
    return s, np.float64(r >> np.uint64(11)) * (1.0 / 9007199254740992.0)
