"""nvbm frontend package."""
