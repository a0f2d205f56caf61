"""Evaluation: the paper's open-loop metrics and closed-loop driving."""
