"""Sweeps over settings: the summary of a Hydra multirun and the Optuna study sweeper.

``sweep`` (``summary.csv`` of every job of a sweep, Ctrl-C included), ``optuna_sweeper`` (the
sweeper behind ``make sweep``: a persistent Optuna study whose trials are pipeline runs).
"""
