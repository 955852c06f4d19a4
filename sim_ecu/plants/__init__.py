"""Continuous-time plant models, integrated more accurately than the estimators' own models."""
