"""Studies built on the batched loop: Monte Carlo, comparisons, the papers' experiments."""
