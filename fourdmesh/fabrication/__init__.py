"""Toolpaths, placement on the bed, G-code, and the one G-code machine, planner and estimate."""
