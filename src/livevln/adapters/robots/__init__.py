"""Robot adapters."""
