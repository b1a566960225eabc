"""lipstream benchmarks: accuracy against the phone truth of the corpus (``training``),
speed, memory and load; their figures, with the commands, in bench/RESULTS.md."""
