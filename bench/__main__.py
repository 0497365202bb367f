"""Benchmarks: python -m bench.monitor, python -m bench.gateway, python -m bench.audit."""
