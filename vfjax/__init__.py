"""vfjax: ValueFormer in JAX."""
