"""Command-line entry points: run, bench, compare."""
