"""nvbm station package."""
