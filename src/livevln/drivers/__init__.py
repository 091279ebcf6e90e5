"""Drivers that run the core: virtual time (discrete events) and, later, real time (threads)."""

from livevln.drivers.virtual import VirtualDriver, VirtualTrace

__all__ = ["VirtualDriver", "VirtualTrace"]
