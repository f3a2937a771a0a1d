"""nvbm sim package."""
