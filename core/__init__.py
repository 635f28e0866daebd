"""caveflow engine."""
