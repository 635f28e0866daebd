"""The Rerun live view: an observer plugin and the writer process it feeds.
"""
