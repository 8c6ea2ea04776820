"""The observer (method.md §2): the belief z and the Rao–Blackwellized particle filter.

Modules: :mod:`~pcbfopt.observer.belief` (the information state z = (θ, x̂, P, log w), its file
format) and :mod:`~pcbfopt.observer.filter` (predict → ``Prediction(a, M, c)``, update → z♯,
the paper's resampling and the remedies — systematic, jitter, fresh particles — and the freeze
diagnostics). Knows nothing of leakage, programs or solvers.
"""
