"""The benchmark scripts (`python benchmarks/NAME.py`); a package so that the tests can import them."""
