"""The cellular automaton's state: the grid of cells (material, grade, origin), its geometry, and
the climb probabilities of FlowSim (Castro et al. 2009). Imports nothing of caveflow.
"""
