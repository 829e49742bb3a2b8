"""Benchmarks behind ``novaplan bench``: medians and ratios against references measured in the same run."""
