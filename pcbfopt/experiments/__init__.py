"""Closed loops built from the rooms below (method.md §9): :mod:`~pcbfopt.experiments.simulate`
(one episode), :mod:`~pcbfopt.experiments.montecarlo` (the probability claims checked over
many), :mod:`~pcbfopt.experiments.audit` (which of the paper's claims hold),
:mod:`~pcbfopt.experiments.demo` (the built-in study) and :mod:`~pcbfopt.experiments.plots`
(figures of their results; presentation only).
"""
