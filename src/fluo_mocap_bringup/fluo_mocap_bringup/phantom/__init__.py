"""Phantom session generator with ground truth (issue 3)."""
