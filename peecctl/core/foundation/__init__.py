"""The foundation: configuration, errors, seeds, serialization, threads; imports nothing else of peecctl."""
