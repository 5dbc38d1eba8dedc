"""The in-context benchmark on real LIBERO scenes (docs/RESULTS.md): `python -m bench.incontext.NAME`, and run.sh."""
