"""MetaWorld simulator tier of the benchmark (see ``benchmarks/sim_tier.py``)."""
