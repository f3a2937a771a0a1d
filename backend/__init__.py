"""nvbm backend package."""
