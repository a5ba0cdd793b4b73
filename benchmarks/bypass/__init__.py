"""Bypass tier: a closed-loop task where averaging the modes fails."""
