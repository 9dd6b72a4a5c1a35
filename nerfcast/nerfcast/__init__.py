"""nerfcast package."""
