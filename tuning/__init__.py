"""Optuna tuning of controller gains, and the gains YAML format."""
