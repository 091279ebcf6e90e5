"""Experiments: scenarios, the episode runner, benchmark aggregation and tables."""
