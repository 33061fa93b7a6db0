"""AsymLoc in JAX."""
