"""Code shared by the benchmark tiers: interval statistics, result caching, aggregation, run metadata."""
