"""Synthetic tier: a conditional action distribution with known modes, trained with the real policy code."""
