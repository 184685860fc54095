"""Evaluation of checkpoints by the paper's protocol: tables and figures."""
