"""Evaluation: metrics and the policy x split x prompt runner."""
