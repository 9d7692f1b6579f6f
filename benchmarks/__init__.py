"""The benchmarks (scripts that measure and save their figures) and their shared helpers (``benchmarks._common``)."""
