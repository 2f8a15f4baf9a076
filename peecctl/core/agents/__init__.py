"""Policies and learners: scripted players here; the learners (SHADOW, baselines) beside them."""
