"""nvbm nvbm package."""
