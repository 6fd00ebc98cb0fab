"""Stereo ranging service for small robots."""

__version__ = "0.1.0"
