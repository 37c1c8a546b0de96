"""Benchmark scripts (run each as `python bench/NAME.py`); a package so that one may import another by name."""
