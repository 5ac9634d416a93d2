"""Evaluation statistics: CALVIN chain metrics with bootstrap intervals (`stats`)."""
