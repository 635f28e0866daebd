"""Many replays and what they tell: the executor (processes or Dask), ensembles, compare,
calibrate, recovery, flow zones, the residual scorer.
"""
