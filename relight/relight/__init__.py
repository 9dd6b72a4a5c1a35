"""relight package."""
