"""Reading a case: the tables (block model, drawpoints, schedule, recordings), case.toml and its
checks, and the caving layouts that write synthetic cases. Imports only `model`.
"""
