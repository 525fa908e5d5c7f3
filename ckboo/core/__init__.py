"""The core every layer shares: the instance and its file format, the one evaluator, solutions,
stops, the solver registry, and small helpers (atomic writes, thread counts, data and cache
locations, code keys)."""
