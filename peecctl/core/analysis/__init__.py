"""Analysis: the paper's metrics and the statistics over per-episode records (pure functions)."""
