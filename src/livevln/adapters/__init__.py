"""Adapters: navigators, robots and time models that implement the ports."""
