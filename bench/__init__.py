"""Benchmarks. Each ``bench/bench_<topic>.py`` runs alone (``python -m bench.bench_<topic>``),
prints its numbers and writes ``bench/results/<topic>.json``; ``python -m bench`` (``make
bench``) runs them all. Targets are checked here, never in timed unit tests."""
