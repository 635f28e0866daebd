"""Outputs of a run (Parquet, MCAP) and the self-contained HTML reports and charts.
"""
