"""Benchmarks of sfftac-jax on CPU: `python -m benchmarks.NAME --help` for NAME in
throughput, side_by_side, gradient_cost, accuracy, tuner. See benchmarks/RESULTS.md."""
