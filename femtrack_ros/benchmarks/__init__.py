"""Runs of the product path against known answers: the validation and speed benchmarks, the soak, the demo."""
