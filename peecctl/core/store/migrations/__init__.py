"""Alembic migrations of runs.db (run through :func:`peecctl.core.store.upgrade`)."""
