"""Reporting: the ablation summary tables, an experiment's MLflow report, figures and frame montages.

May import :mod:`synloc_exp.evaluation`, :mod:`synloc_exp.data` and the algorithms; never orchestration or tasks.
"""
