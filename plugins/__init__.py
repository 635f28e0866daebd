"""caveflow rule sets."""
