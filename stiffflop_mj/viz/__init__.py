"""Figures and headless rendering of the surgical scene (an edge: side effects happen here)."""
