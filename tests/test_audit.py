"""The audit reproduces method.md §11 with numbers: each false claim fails, each sound one holds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pcbfopt.errors import ParameterError
from pcbfopt.experiments import audit


def test_theorem1_example_numbers():
    r = audit.theorem1_example()
    v = r.values
    assert not r.holds
    assert v["exact_kl"] == pytest.approx(math.log(100), abs=0.01)
    assert v["paper"] == pytest.approx(9.58, abs=0.01)
    assert v["joint"] == pytest.approx(3.99, abs=0.01)
    assert v["sound"] == pytest.approx(4.45, abs=0.01)


def test_theorem1_random_and_valid_bounds():
    paper, valid = audit.theorem1_random(beliefs=80, samples=4000, seed=1)
    assert valid.holds
    assert all(valid.values[k] == 0 for k in ("sound", "joint", "marg", "upper"))
    assert paper.values["beliefs"] == 80


def test_unit_dependence_shift_is_log_scale():
    r = audit.unit_dependence(scale=100.0, samples=4000)
    (p1, p2), (s1, s2), (k1, k2) = r.values["paper"], r.values["sound"], r.values["kl"]
    assert not r.holds
    assert p2 - p1 == pytest.approx(math.log(100.0), rel=1e-12)  # (n − 1) log c, n = 2
    assert s2 == pytest.approx(s1, abs=1e-9) and k2 == pytest.approx(k1, abs=1e-9)


def test_effective_mass_counterexample():
    r = audit.effective_mass()
    assert not r.holds
    assert r.values["N_eff"] == 1
    assert r.values["lhs"] == pytest.approx(0.499, abs=1e-9)
    assert r.values["rhs"] == pytest.approx(0.300, abs=1e-3)


def test_gradient_formula_rows():
    fixed, innov, post, lip = audit.gradient_formula()
    assert fixed.holds and innov.holds
    assert not post.holds and post.values["rel_err"] > 0.1
    assert not lip.holds
    g = lip.values["grad_norms"]
    assert g[2] > 50 * g[0]  # grows ∝ ‖y‖


def test_u_b_without_one_over_dt_leaves_the_envelope():
    r = audit.u_b_scaling()
    assert not r.holds and r.values["first_out"] is not None


def test_lemma1_printed_fails_sound_holds():
    printed, proof, sound = audit.lemma1(draws=2000, seed=0)
    assert printed.values["printed"] == 0.0  # D_q = 0, μ = 0: Δ_b = B1 = 0
    assert not printed.holds and printed.values["successes"] < 0.5 * 2000
    assert proof.holds and sound.holds


def test_lemma2_holds_and_is_conservative():
    for r in audit.lemma2(draws=600, seed=0):
        assert r.holds
        assert r.values["Delta_r"] > r.values["quantile"]


def test_sup_infinite_psi_grows_like_a_squared():
    r = audit.sup_infinite()
    ps = r.values["psi"]
    assert not r.holds and ps[2] > 90 * ps[1] > 0


def test_theorem2_iteration_and_freezing(monkeypatch):
    """method.md §11.6's finding: on closed-loop runs with β = b(z_0), α = 0.5, steps whose event
    b(z_{k+1}) ≥ αb(z_k) held still left C^β (no guarantee after them). The counts are recomputed
    here from the runs' own logs (the simulate calls are recorded), not read off the row."""
    import pcbfopt.experiments.simulate as sim

    logs = []
    real = sim.simulate

    def recording(*a, **kw):
        res = real(*a, **kw)
        logs.append(res.log)
        return res

    monkeypatch.setattr(sim, "simulate", recording)
    r = audit.theorem2_iteration(seeds=3, n_jobs=1)
    monkeypatch.undo()
    assert len(logs) == 3
    inside = held = left = 0
    for log in logs:
        b = np.asarray(log["b_sound"], dtype=float)
        beta = b[0]
        for k in range(len(b) - 1):
            if b[k] >= beta:
                inside += 1
                if b[k + 1] >= 0.5 * b[k]:
                    held += 1
                    left += int(b[k + 1] < beta)
    v = r.values
    assert (v["inside"], v["held"], v["left"]) == (inside, held, left)
    assert inside > 0 and 0 < left <= held <= inside  # the finding: z' leaves C^β ...
    assert not r.holds  # ... so the row reports the claim as failing
    assert f"left C^β in {left}" in r.measured
    f = audit.freezing(seeds=2, n_jobs=2)
    assert not f.holds and f.values["froze_paper"] >= 1 and f.values["froze_robust"] == 0


def test_run_audit_table_and_selection():
    rows = audit.run_audit(draws=200, beliefs=10, only=["effective_mass", "u_b_scaling"])
    assert [r.ref for r in rows] == ["§11.5", "§11.2"]
    md = audit.to_markdown(rows)
    assert md.count("\n") == 4 and "**no**" in md
    with pytest.raises(ParameterError, match="only"):
        audit.run_audit(only=["nonsense"])
    with pytest.raises(ParameterError, match="draws"):
        audit.run_audit(draws=1)


def test_every_registered_audit_is_named():
    assert set(audit.AUDITS) >= {
        "theorem1_example", "theorem1_random", "unit_dependence", "gradient_formula",
        "u_b_scaling", "effective_mass", "lemma1", "lemma2", "sup_infinite",
        "theorem2_iteration", "freezing",
    }
    assert np.all([callable(f) for f in audit.AUDITS.values()])
