"""Benchmarks behind ``wamctl bench``; each prints one JSON object."""
