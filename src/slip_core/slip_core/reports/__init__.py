"""Reports: the offline evaluation, the benchmarks, the run report and every plot (matplotlib lives here)."""
