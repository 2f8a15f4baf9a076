"""One module per schema revision of runs.db, oldest first."""
