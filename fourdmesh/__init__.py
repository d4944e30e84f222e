"""fourdmesh: design 4D-printed morphing mesh surfaces (the 4DMesh method) and print them."""

__version__ = "0.1.0"
