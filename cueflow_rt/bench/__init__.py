"""Benchmarks behind ``cueflow bench``. Each module exposes ``main(argv) -> int`` and prints ratios
measured side by side in one run."""
