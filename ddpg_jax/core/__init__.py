"""The base layer: process-level helpers, file and folder checks, and the one validation helper of every config."""
