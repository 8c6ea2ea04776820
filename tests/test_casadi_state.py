"""The ``casadi`` backend's qpOASES state across solves (solvers/casadi_.py, "qpOASES state";
method.md §5.5, interchangeable backends): a failed or infeasible solve must not poison the later
solves of the same shape, and consecutive feasible steps keep hot-starting.

The reference is a second backend (clarabel), never casadi's own earlier answer; each step's
program is loaded fresh and dropped after its solve, as in a control loop (a dropped program's
qpOASES memory goes back to the Function's pool and is handed to the next step).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("casadi")

import pcbfopt as po  # noqa: E402
from pcbfopt.bench.problems import load_sets  # noqa: E402
from pcbfopt.program.solution import Status  # noqa: E402
from pcbfopt.solvers import casadi_  # noqa: E402

PROBLEMS = Path(__file__).resolve().parents[1] / "benchmarks" / "problems"
pytestmark = pytest.mark.skipif(not (PROBLEMS / "n2-infeasible-ind").is_dir(),
                                reason="benchmark problem sets not present")


@functools.lru_cache(maxsize=1)
def _entries() -> dict:
    sets = {s.name: s for s in load_sets(PROBLEMS, ["n2-infeasible-ind", "n2-lin-seq"])}
    return {f"{s}/{e.name}": e.path for s in sets for e in sets[s].programs}


@functools.cache
def _clarabel(name: str) -> tuple[Status, Status, np.ndarray | None]:
    """clarabel's verdict on the program, and its verdict and x on the 32-facet polytope that
    the casadi backend is given (the same QP, solved by an interior-point method)."""
    p = po.Program.load(_entries()[name])
    exact = po.solvers.solve(p, "clarabel").status
    poly = po.solvers.solve(p.to_polytope(32), "clarabel")
    return exact, poly.status, None if poly.x is None else np.array(poly.x)


def _step(solver: po.solvers.Solver, name: str) -> po.Solution:
    p = po.Program.load(_entries()[name])  # fresh: a new step's program
    sol = solver.solve(p)
    del p  # dropped: its qpOASES memory is released to the pool for the next step
    return sol


def _check(sol: po.Solution, name: str) -> None:
    exact, poly, x = _clarabel(name)
    # qpOASES' answer from a memory whose last solve failed (pcbfopt's Farkas check may still
    # turn it into the right verdict: the text is the symptom)
    assert "homotopy as previous QP is not solved" not in sol.backend_status, name
    assert sol.status is exact, (name, sol.status, exact, sol.backend_status)
    assert sol.status is poly, (name, sol.status, poly)
    if x is not None:
        assert sol.x is not None
        np.testing.assert_allclose(sol.x, x, atol=1e-5, err_msg=name)


SEQUENCE = [f"n2-infeasible-ind/{i:03d}" for i in range(24)] + ["n2-lin-seq/000"]


@pytest.mark.parametrize("error_on_fail", [False, True])
def test_infeasible_set_then_feasible_step_gives_clarabels_verdicts(error_on_fail: bool,
                                                                   capfd) -> None:
    """The benchmark's failure: the programs of n2-infeasible-ind one after another, then
    n2-lin-seq/000 — which came back "Unable to perform homotopy as previous QP is not
    solved". Every verdict is clarabel's, at default settings and with ``error_on_fail``
    (the dict call, where a failed solve raises inside CasADi), and nothing is printed."""
    names = [n for n in SEQUENCE if n in _entries()]
    assert len(names) == len(SEQUENCE)
    solver = po.solvers.Solver("casadi", error_on_fail=error_on_fail)
    sols = [_step(solver, n) for n in names]
    for n, sol in zip(names, sols, strict=True):
        _check(sol, n)
    assert sols[-1].status is Status.optimal
    assert sum(s.status is Status.infeasible for s in sols) >= 20  # a real infeasible run
    out = capfd.readouterr()
    assert "ERROR" not in out.out + out.err


def _iterations(program: po.Program) -> int:
    """qpOASES' working-set changes in the last solve of the program's buffered setup."""
    poly = program.to_polytope(32)
    setup = next(v for v in poly.backend_cache.values() if isinstance(v, casadi_._QPSetup))
    return int(setup.buf.stats()["iter_count"])


def test_consecutive_feasible_steps_hot_start_and_a_failure_restarts_cold() -> None:
    """Consecutive feasible steps keep the structure's Function and hot-start from the
    previous step (re-solving a step needs 0 working-set changes where a cold start needs
    several); after an infeasible step the next one starts cold on a new Function — with the
    working-set changes of a cold start, and clarabel's solution."""
    solver = po.solvers.Solver("casadi")
    feasible = [f"n2-lin-seq/{i:03d}" for i in range(5)]
    for n in feasible:
        assert _clarabel(n)[0] is Status.optimal
    p = po.Program.load(_entries()[feasible[0]])
    _check(solver.solve(p), feasible[0])
    fn = next(v for v in p.to_polytope(32).backend_cache.values()
              if isinstance(v, casadi_._QPSetup)).fn
    del p
    for n in feasible[1:]:
        p = po.Program.load(_entries()[n])
        _check(solver.solve(p), n)
        del p
        q = po.Program.load(_entries()[n])  # the same step again: hot start from its solution
        _check(solver.solve(q), n)
        assert _iterations(q) == 0, n
        setup = next(v for v in q.to_polytope(32).backend_cache.values()
                     if isinstance(v, casadi_._QPSetup))
        assert setup.fn is fn  # no rebuild after successful solves
        del q, setup
    # a cold start of the last step, on a Function of its own (an independent count)
    cold_key = {"printLevel": "none", "error_on_fail": False, "nWSR": 10_000}
    cold = po.solvers.Solver("casadi", **cold_key)
    r = po.Program.load(_entries()[feasible[-1]])
    _check(cold.solve(r), feasible[-1])
    n_cold = _iterations(r)
    assert n_cold > 0
    del r
    # an infeasible program of the same shape, then the feasible step again
    bad = "n2-infeasible-ind/001"
    b = po.Program.load(_entries()[bad])
    assert b.to_polytope(32).n_in == po.Program.load(_entries()[feasible[-1]]).to_polytope(
        32).n_in
    sol = solver.solve(b)
    _check(sol, bad)
    del b
    q = po.Program.load(_entries()[feasible[-1]])
    _check(solver.solve(q), feasible[-1])
    assert _iterations(q) == n_cold  # cold, as on a fresh Function
    setup = next(v for v in q.to_polytope(32).backend_cache.values()
                 if isinstance(v, casadi_._QPSetup))
    assert setup.fn is not fn


@pytest.mark.parametrize("bad", ["n2-infeasible-ind/001", "n2-infeasible-ind/009"])
@pytest.mark.parametrize("error_on_fail", [False, True])
def test_programs_set_up_before_a_failure_are_solved_again(error_on_fail: bool,
                                                          bad: str) -> None:
    """Program objects kept across a failed solve of their shape and solved again: the failed
    one itself (its buffer's memory failed) and one set up before it (with ``error_on_fail``
    each solve is a dict call, its memory taken from the Function's pool — the failed one's
    memory went back there). Each solve gives clarabel's verdict."""
    solver = po.solvers.Solver("casadi", error_on_fail=error_on_fail,
                               nWSR=12_346 + error_on_fail)  # Functions of this test's own
    good = "n2-lin-seq/004"  # bad: 001 infeasible; 009 undecided (a qpOASES error status,
    # and pcbfopt finds no Farkas certificate with clarabel either)
    # the answer of a cold start: the first solve on a Function of its own
    cold = po.solvers.Solver("casadi", error_on_fail=error_on_fail, nWSR=12_348 + error_on_fail
                             ).solve(po.Program.load(_entries()[bad])).backend_status
    a = po.Program.load(_entries()[good])
    b = po.Program.load(_entries()[bad])
    _check(solver.solve(a), good)
    _check(solver.solve(b), bad)
    for _ in range(2):  # after its own failure: a cold start again, not a hot start from it
        sol = solver.solve(b)
        _check(sol, bad)
        assert sol.backend_status == cold
    _check(solver.solve(a), good)
    _check(solver.solve(b), bad)
    _check(solver.solve(a), good)


def test_freed_qpoases_instance_does_not_turn_its_error_messages_on(capfd) -> None:
    """qpOASES' destructor makes its global error messages visible: a Function forgotten
    after a failure dies with its program, and a later hot start that stops infeasible would
    print "ERROR: Premature homotopy termination …" — unless the backend hides them again."""
    import gc

    solver = po.solvers.Solver("casadi", nWSR=12_345)  # Functions of this test's own
    feasible, other_shape, infeasible = ("n2-lin-seq/004", "n2-infeasible-ind/000",
                                         "n2-lin-seq/005")
    _check(_step(solver, feasible), feasible)  # a warm memory of this shape
    _check(_step(solver, other_shape), other_shape)  # fails: its Function is forgotten
    gc.collect()  # ... and freed
    assert casadi_._HIDE[0] is False  # the case is exercised: qpOASES' messages are on
    sol = _step(solver, infeasible)  # hot start from the feasible step: stops infeasible
    _check(sol, infeasible)
    out = capfd.readouterr()
    assert "ERROR" not in out.out + out.err


hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies
POOL = ([f"n2-infeasible-ind/{i:03d}" for i in range(0, 24, 3)]
        + [f"n2-infeasible-ind/{i:03d}" for i in (1, 9, 19)]
        + [f"n2-lin-seq/{i:03d}" for i in range(8)])


@hypothesis.settings(max_examples=15, deadline=None, derandomize=True)
@hypothesis.given(st.lists(st.sampled_from(POOL), min_size=1, max_size=10),
                  st.booleans())
def test_verdict_does_not_depend_on_the_previous_solves(seq: list[str], keep: bool) -> None:
    """For any order of feasible, infeasible and undecidable programs (kept alive or dropped
    after their step), each verdict and solution is clarabel's on that program alone."""
    solver = po.solvers.Solver("casadi")
    kept = []
    for n in seq:
        p = po.Program.load(_entries()[n])
        _check(solver.solve(p), n)
        if keep:
            kept.append(p)
        del p
