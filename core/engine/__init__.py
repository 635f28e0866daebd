"""The shift loop: `simulate(case) -> RunResult`, the drawer and its compiled void walk, draw
control and shut-off, the footprint of openings laid on the grid.
"""
