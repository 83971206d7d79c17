"""Readers and writers of the survey formats graphcal handles (one module per format)."""
