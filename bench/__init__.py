"""lipstream benchmarks: speech corpus with known phoneme timing, ground truth, metrics."""
