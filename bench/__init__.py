"""Benchmarks: scripts that measure things side by side in one run and print a table of ratios."""
