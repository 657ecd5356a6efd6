"""Offline: datasets, surrogate estimators, the trainer, deadbeat-law tabulation (scikit-learn lives here)."""
