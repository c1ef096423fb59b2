"""Evaluation: closed-loop episodes, metrics, reports and videos."""
