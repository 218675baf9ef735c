"""OpenMoCap: optical marker-based motion capture."""

__version__ = "0.1.0"
