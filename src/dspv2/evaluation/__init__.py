"""Evaluation: simulator rollouts, success statistics with confidence intervals, reports."""
