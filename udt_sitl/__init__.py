"""udt-sitl: the companion product, the force model and the entry points."""

__version__ = "0.1.0"
