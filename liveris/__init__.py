"""LIVE-RIS: real-time actuation of a drone-mounted 1-bit RIS."""

__version__ = "0.1.0"
