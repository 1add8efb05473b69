"""Experiments that produce the committed results (figures, tables, JSON) under ``results/``."""
