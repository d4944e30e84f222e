"""Designs in several pieces: the split, each piece's design and bed, the joins, their files."""
