"""Benchmarks of the CF-VLA plugin (not part of the installed package; see benchmarks/README.md)."""
