"""Benchmarks that print ratios (not tests), run from the repository root as `python -m bench.NAME`; servers start
through contextflow.server.launch, and nothing here copies served logic. Importing a module does no work."""
