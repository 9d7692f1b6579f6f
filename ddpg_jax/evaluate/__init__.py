"""Measuring policies: fixed-pair evaluation on every backend, the frozen-policy rollout, its diagnostics,
plots and videos, the precision probe."""
