"""Draw strategies and layout design studies over ensembles.
"""
