"""The problem files ``pcbfopt bench --programs`` reads: each loader on files written by the
format's own writer (qpsolvers.Problem.save, numpy.savez, scipy.io.savemat in the layout
qpbenchmark reads), the rejection line, and the refusal of pickles."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.sparse as sp
from _qp_files import equality_mat, hs21_mat

from pcbfopt.bench import formats, problems, sparse
from pcbfopt.bench.formats import ACCEPTED, QP, FileFormat, UnsupportedFile, read_problem
from pcbfopt.program.cone import SOC, Program
from pcbfopt.solvers import Solver


# ---------------------------------------------------------------------------- loaders
def test_qpsolvers_save_with_none_entries_is_read():
    qpsolvers = pytest.importorskip("qpsolvers")
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        P, q = np.diag([1.0, 2.0, 3.0]), np.array([1.0, -1.0, 0.5])
        G, h = np.array([[1.0, 1.0, 1.0]]), np.array([1.0])
        qpsolvers.Problem(P, q, G, h, lb=np.zeros(3)).save(Path(tmp) / "box")  # A, b, ub None
        path = Path(tmp) / "box.npz"
        with np.load(path, allow_pickle=False) as f:  # the format stores None as pickles
            assert set(f.files) == {"P", "q", "G", "h", "A", "b", "lb", "ub"}
            with pytest.raises(ValueError):
                f["A"]
        qp = read_problem(path)
    assert isinstance(qp, QP) and qp.fmt is FileFormat.qpsolvers
    assert np.array_equal(qp.P, P) and np.array_equal(qp.q, q)
    assert np.array_equal(qp.G, G) and np.array_equal(qp.h, h)
    assert qp.n_eq == 0 and np.array_equal(qp.lb, np.zeros(3)) and np.isinf(qp.ub).all()
    # the same answer as qpsolvers on its own problem
    ref = qpsolvers.solve_qp(P, q, G, h, lb=np.zeros(3), solver="clarabel")
    sol = Solver("clarabel").solve(qp.to_program())
    assert np.allclose(sol.x, ref, atol=1e-6)


def test_qpsolvers_save_of_a_sparse_matrix_is_refused_not_dropped(tmp_path):
    """qpsolvers stores a sparse G as a pickled object (and its own load reads None for it,
    dropping the constraint): here the file is refused with the reason."""
    qpsolvers = pytest.importorskip("qpsolvers")
    qpsolvers.Problem(np.eye(2), np.ones(2), sp.csc_matrix(np.ones((1, 2))),
                      np.array([1.0])).save(tmp_path / "sparseG")
    with pytest.raises(UnsupportedFile) as exc:
        read_problem(tmp_path / "sparseG.npz")
    msg = str(exc.value)
    assert "G is a pickled object" in msg and "scipy.sparse" in msg and ACCEPTED in msg


@pytest.mark.parametrize("arrays, nv, n_in, n_eq", [
    ({"P": np.eye(2), "q": [1.0, -1.0], "G": [[1.0, 1.0]], "h": [0.5]}, 2, 1, 0),
    ({"q": [1.0, 2.0, 3.0], "lb": np.zeros(3), "ub": np.ones(3)}, 3, 0, 0),  # an LP
    ({"P": np.eye(2)}, 2, 0, 0),  # q = 0
    ({"P": np.eye(2), "q": [0.0, 1.0], "A": [1.0, 1.0], "b": [1.0]}, 2, 0, 1),  # 1-D A: a row
])
def test_plain_npz_with_a_subset_of_the_keys(tmp_path, arrays, nv, n_in, n_eq):
    np.savez(tmp_path / "p.npz", **{k: np.asarray(v, dtype=float) for k, v in arrays.items()})
    qp = read_problem(tmp_path / "p.npz")
    assert isinstance(qp, QP) and (qp.nv, qp.n_in, qp.n_eq) == (nv, n_in, n_eq)
    assert qp.fmt is FileFormat.npz and not qp.sparse


def test_maros_meszaros_mat_as_qpbenchmark_reads_it(tmp_path):
    qp = read_problem(hs21_mat(tmp_path / "HS21.mat"))
    assert isinstance(qp, QP) and qp.fmt is FileFormat.maros_meszaros and qp.sparse
    # the bound rows became lb/ub, the one-sided row 10 x1 - x2 >= 10 one inequality
    assert np.array_equal(qp.lb, [2.0, -50.0]) and np.array_equal(qp.ub, [50.0, 50.0])
    assert qp.n_eq == 0 and qp.n_in == 1
    assert np.allclose(qp.G.toarray(), [[-10.0, 1.0]]) and np.allclose(qp.h, [-10.0])
    res = sparse.solve(qp, "clarabel", {})
    assert res.status == "optimal" and np.allclose(res.x, [2.0, 0.0], atol=1e-8)
    fig = sparse.figures(qp, res.x, res.y, res.z, res.z_box)
    assert fig.objective == pytest.approx(0.04, abs=1e-9)
    assert fig.primal_residual < 1e-9 and fig.dual_residual < 1e-7 and fig.duality_gap < 1e-7
    dense = Solver("clarabel").solve(qp.to_program())
    assert dense.objective == pytest.approx(0.04, abs=1e-9)


def test_mat_rows_with_equal_sides_are_equalities(tmp_path):
    qp = read_problem(equality_mat(tmp_path / "EQ.mat"))
    assert qp.n_eq == 1 and qp.n_in == 0 and np.array_equal(qp.b, [1.0])
    res = sparse.solve(qp, "clarabel", {})
    # an interior point's x on an active bound is off by about the square root of its gap
    assert np.allclose(res.x, [1.0, 0.0], atol=1e-5)
    fig = sparse.figures(qp, res.x, res.y, res.z, res.z_box)
    assert fig.objective == pytest.approx(-0.5, abs=1e-8) and fig.dual_residual < 1e-7


def test_sparse_figures_against_a_direct_computation():
    qp = QP(sp.csc_matrix(np.diag([2.0, 1.0])), np.array([1.0, -1.0]),
            sp.csc_matrix(np.array([[1.0, 1.0]])), np.array([0.5]),
            sp.csc_matrix(np.array([[1.0, -1.0]])), np.array([0.0]),
            np.array([-1.0, -np.inf]), np.array([np.inf, 2.0]), FileFormat.npz)
    x, y, z, zb = np.array([0.3, 0.4]), np.array([0.2]), np.array([0.1]), np.array([-0.05, 0.0])
    P, G, A = qp.P.toarray(), qp.G.toarray(), qp.A.toarray()
    primal = max(0.0, (G @ x - qp.h).item(), abs((A @ x - qp.b).item()), -1.0 - 0.3, 0.4 - 2.0)
    dual = np.abs(P @ x + qp.q + G.T @ z + A.T @ y + zb).max()
    gap = abs(x @ P @ x + qp.q @ x + qp.h @ z + qp.b @ y + (-1.0) * (-0.05))
    f = sparse.figures(qp, x, y, z, zb)
    assert f.primal_residual == pytest.approx(primal) and f.dual_residual == pytest.approx(dual)
    assert f.duality_gap == pytest.approx(gap)
    assert f.objective == pytest.approx(0.5 * x @ P @ x + qp.q @ x)


def test_pcbfopt_program_files_stay_programs(tmp_path):
    p = Program(np.eye(2), -np.array([3.0, 4.0]), cones=(SOC.ball(np.eye(2), np.zeros(2), 1.0),))
    p.save(tmp_path / "prog.npz")
    back = read_problem(tmp_path / "prog.npz")
    assert isinstance(back, Program) and len(back.cones) == 1
    assert formats.problem_info(back).fmt is FileFormat.pcbfopt


# ---------------------------------------------------------------------------- rejections
@pytest.mark.parametrize("make, reason", [
    (lambda d: (d / "a.txt").write_text("hello"), "suffix '.txt'"),
    (lambda d: (d / "b.npz").write_text("not a zip"), "not an .npz file"),
    (lambda d: np.savez(d / "c.npz", G=np.ones((1, 2)), q=np.ones(2)), "G without h"),
    (lambda d: np.savez(d / "d.npz", X=np.ones(2)), "unknown arrays ['X']"),
    (lambda d: scipy.io.savemat(d / "e.mat", {"Q": np.eye(2)}), "a .mat file without"),
    (lambda d: np.savez(d / "f.npz", P=np.array([[1.0, 2.0], [0.0, 1.0]]), q=np.ones(2)),
     "P is not symmetric"),
])
def test_each_rejected_file_gets_one_line_saying_what_is_accepted(tmp_path, make, reason):
    folder = tmp_path / "mine"
    folder.mkdir()
    make(folder)
    np.savez(folder / "good.npz", P=np.eye(2), q=np.ones(2))
    lines: list[str] = []
    (s,) = problems.load_sets(folder, warn=lines.append)
    assert [e.name for e in s.programs] == ["good"]
    assert len(lines) == 1 and "\n" not in lines[0]
    assert reason in lines[0] and lines[0].endswith(ACCEPTED)
    assert "pcbfopt program" in lines[0] and "qpsolvers.Problem.save" in lines[0]
    assert "Maros-Meszaros .mat" in lines[0]


def test_a_folder_of_which_nothing_is_readable_is_an_error(tmp_path):
    from pcbfopt.errors import ParameterError

    (tmp_path / "x.npz").write_text("junk")
    with pytest.raises(ParameterError, match="no file of .* could be read"):
        problems.load_sets(tmp_path, warn=None)


# ---------------------------------------------------------------------------- pickles
class _Evil:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def test_a_malicious_pickle_is_refused_not_executed(tmp_path):
    marker = tmp_path / "marker"
    evil = np.empty((), dtype=object)
    evil[()] = _Evil(str(marker))
    np.savez(tmp_path / "evil.npz", P=np.eye(2), q=np.ones(2), G=evil, h=np.ones(1))
    with zipfile.ZipFile(tmp_path / "evil.npz") as zf:  # the pickle is really in there
        assert b"exec" in zf.read("G.npy")
    with pytest.raises(UnsupportedFile) as exc:
        read_problem(tmp_path / "evil.npz")
    assert "G is a pickled object" in str(exc.value) and "exec" in str(exc.value)
    assert not marker.exists()
    # the folder loader refuses it the same way, still without running it
    lines: list[str] = []
    np.savez(tmp_path / "ok.npz", P=np.eye(2), q=np.ones(2))
    problems.load_sets(tmp_path, warn=lines.append)
    assert len(lines) == 1 and "evil.npz" in lines[0] and not marker.exists()


def test_a_whole_file_pickle_named_npz_is_refused_unread(tmp_path):
    marker = tmp_path / "marker"
    (tmp_path / "p.npz").write_bytes(pickle.dumps(_Evil(str(marker))))
    with pytest.raises(UnsupportedFile, match="not an .npz file"):
        read_problem(tmp_path / "p.npz")
    assert not marker.exists()


def test_only_a_pickled_none_is_accepted(tmp_path):
    """An object array that names only numpy's globals but holds something else is refused
    too, and a 0-d None is read as an absent array."""
    five = np.empty((), dtype=object)
    five[()] = 5
    np.savez(tmp_path / "five.npz", P=np.eye(2), q=np.ones(2), lb=five)
    with pytest.raises(UnsupportedFile, match="lb is a pickled object that is not None"):
        read_problem(tmp_path / "five.npz")
    np.savez(tmp_path / "none.npz", P=np.eye(2), q=np.ones(2), lb=np.array(None))
    qp = read_problem(tmp_path / "none.npz")
    assert np.isinf(qp.lb).all() and qp.lb[0] < 0
