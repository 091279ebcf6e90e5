"""Navigator adapters."""
