"""Semantic Bodies: semantic measurements to rigged, animated glTF human bodies."""

__version__ = "0.1.0"
