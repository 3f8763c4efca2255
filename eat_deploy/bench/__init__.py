"""Benchmarks behind ``eat-deploy bench``: each returns a dict of measured figures."""
