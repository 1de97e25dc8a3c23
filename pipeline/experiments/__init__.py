"""What is measured with the phases: the benchmark grid, the speed benchmarks, and runs repeated from
their records."""
