"""The one switch of compiled code (pcbfopt._compiled) and the first run's numpy paths.

- ``PCBFOPT_NO_NUMBA=1``: the quick start's calls (the exact KL's large-sample engine too) run
  without numba ever being imported;
- a first run (an empty numba cache): the numpy references run, one background compile is
  started, one line on stderr says so, and a group's kernels are used from the moment its
  marker exists;
- the numpy forms of the observer's likelihood and of log S at many weight vectors equal the
  plain formulas they replaced (numpy's einsum and a log-sum-exp per kernel).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.special import logsumexp

from pcbfopt import _compiled
from pcbfopt.leakage.bounds import log_S_batch
from pcbfopt.observer.filter import Prediction, log_likelihood

ROOT = Path(__file__).resolve().parents[1]

_QUICK_START = """
import numpy as np
import pcbfopt as po
sc = po.Scenario.default().with_(observer={"N": 200, "N0": 100})
rng = np.random.default_rng(0)
z = po.Belief.initial(sc, sc.agent.x0, rng)
x = sc.agent.x0
for k in range(1, 4):
    x = sc.reference(k * sc.dt)
    z = po.step(z, x + rng.multivariate_normal(np.zeros(2), sc.Delta), sc, rng)
po.lower_bound(z, sc, kind="paper"); po.lower_bound(z, sc); po.upper_bound(z, sc)
po.exact_kl(z, sc, samples=60000, rng=rng)  # samples x particles >= 1e7: the compiled engine
pred = po.predict(z, sc, rng)
po.certificates(z, pred, sc, x=x, t=0.3)
sol = po.solve_step(z, pred, sc, x=x, t=0.3)
po.certify(z, pred, sc, x=x, t=0.3, u=sol.u)
"""


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items()
            if k not in ("PCBFOPT_NO_NUMBA", "PCBFOPT_KERNELS", "PCBFOPT_KERNELS_NOTICE_GIVEN")}
    return subprocess.run([sys.executable, "-c", code], env={**full, **env}, cwd=ROOT,
                          capture_output=True, text=True, timeout=600, check=False)


def test_no_numba_switch_is_honoured_everywhere():
    """With PCBFOPT_NO_NUMBA=1 numba is never imported (so nothing is compiled), even by the
    exact KL at a sample size where it would take its compiled engine."""
    code = _QUICK_START + (
        "import sys, json\n"
        "from pcbfopt import _compiled\n"
        "print(json.dumps([_compiled.ENABLED, 'numba' in sys.modules]))\n"
    )
    r = _run(code, {"PCBFOPT_NO_NUMBA": "1"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [False, False]
    assert "compiling" not in r.stderr


def test_explicit_compiled_engine_is_refused_when_switched_off():
    from pcbfopt.errors import ParameterError

    code = (
        "import numpy as np, pcbfopt as po\n"
        "from pcbfopt.errors import ParameterError\n"
        "sc = po.Scenario.default().with_(observer={'N': 50, 'N0': 25})\n"
        "z = po.Belief.initial(sc, sc.agent.x0, np.random.default_rng(0))\n"
        "try:\n"
        "    po.exact_kl(z, sc, samples=100, rng=np.random.default_rng(0), engine='numba')\n"
        "except ParameterError as e:\n"
        "    print('refused:', e)\n"
    )
    assert ParameterError  # the error type the child prints
    r = _run(code, {"PCBFOPT_NO_NUMBA": "1"})
    assert r.returncode == 0, r.stderr
    assert "refused:" in r.stdout and "PCBFOPT_NO_NUMBA" in r.stdout


@pytest.mark.skipif(not _compiled.ENABLED, reason="numba not installed or switched off")
def test_first_run_runs_numpy_says_so_once_and_swaps_in_ready_groups(tmp_path):
    """An empty cache: the calls run their numpy references (no kernel loaded), one background
    compile is started (its process is stubbed here), one line on stderr says what is prepared
    and for how long; once a group's marker exists its kernels are used."""
    code = (
        "import subprocess, json\n"
        "calls = []\n"
        "class _Stub:\n"
        "    def __init__(self, cmd, **kw):\n"
        "        calls.append(cmd)\n"
        "subprocess.Popen = _Stub  # the background compile, not started in this test\n"
        + _QUICK_START +
        "from pcbfopt import _compiled\n"
        "before = sorted(_compiled._LOADED)\n"
        "cold = [_compiled.kernels(p) is None for p in _compiled.PASSES]\n"
        "_compiled.mark_ready('step')  # what the background process does once compiled\n"
        "_compiled._state['next_poll'] = 0.0\n"
        "after = [_compiled.kernels(p) is not None for p in ('observer', 'cloud', 'kkt')]\n"
        "print(json.dumps({'calls': calls, 'before': before, 'cold': cold, 'after': after,\n"
        "                  'sampled': _compiled.kernels('sampled') is None}))\n"
    )
    r = _run(code, {"NUMBA_CACHE_DIR": str(tmp_path), "PCBFOPT_KERNELS": "background"})
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["calls"] == [[sys.executable, "-m", "pcbfopt.experiments.prepare"]]
    assert out["before"] == [] and all(out["cold"])
    assert all(out["after"]) and out["sampled"]
    lines = [ln for ln in r.stderr.splitlines() if "pcbfopt:" in ln]
    assert len(lines) == 1, r.stderr
    assert "compiling the numba kernels" in lines[0] and "min" in lines[0]


def test_likelihood_equals_the_einsum_form():
    rng = np.random.default_rng(3)
    for n in (2, 3):
        N, K = 40, 7
        A = rng.normal(size=(N, n, n))
        M = A @ A.transpose(0, 2, 1)
        a, c, y = rng.normal(size=(N, n)), rng.normal(size=N), rng.normal(size=(K, n))
        pred = Prediction(a=a, M=M, c=c, prior=M, Sinv=M, filter="exact")
        for yy in (y, y[0]):
            d = yy[..., None, :] - a
            ref = c - 0.5 * np.einsum("...ji,jik,...jk->...j", d, M, d)
            np.testing.assert_allclose(log_likelihood(pred, yy), ref, rtol=1e-13, atol=1e-12)


def test_log_S_batch_equals_a_log_sum_exp_per_kernel():
    """The one-exponential form against logsumexp per row and kernel, with zero weights, a
    row whose sums underflow (the exact form takes over) and unnormalised rows."""
    rng = np.random.default_rng(5)
    K, N = 9, 300
    lw = 3.0 * rng.normal(size=(K, N))
    lw[1, :150] = -np.inf
    L = -5.0 * rng.random((4, N))
    L[2] -= 900.0  # exp underflows: the exact form
    for normalised in (False, True):
        w = lw - logsumexp(lw, axis=1, keepdims=True) if normalised else lw
        ref = logsumexp(w[:, None, :] + L[None], axis=2)
        if not normalised:
            ref -= logsumexp(w, axis=1)[:, None]
        np.testing.assert_allclose(log_S_batch(w, L, normalised=normalised), ref,
                                   rtol=1e-12, atol=1e-12)


@pytest.mark.skipif(not _compiled.ENABLED, reason="numba not installed or switched off")
def test_demo_first_run_runs_on_numpy_and_says_so_once(tmp_path):
    """The demo on an empty cache (the background compile stubbed; one job, so that no worker
    process starts a real compile): its runs go through on the numpy paths (the verified run
    last, not waiting for a compile that is not running), the summary says it was a first run,
    and the notice is printed once."""
    code = (
        "import subprocess, json\n"
        "class _Stub:\n"
        "    def __init__(self, cmd, **kw):\n"
        "        pass\n"
        "subprocess.Popen = _Stub\n"
        "from pcbfopt.experiments.demo import run_demo\n"
        "from pcbfopt.experiments.settings import SimulationSettings\n"
        "from pcbfopt.scenario import Scenario\n"
        "sc = Scenario.default().with_(observer={'N': 60, 'N0': 30})\n"
        f"s = run_demo({str(tmp_path / 'demo')!r}, seeds=1, progress=False, sc=sc,\n"
        "             settings=SimulationSettings(horizon=0.6, exact_kl_samples=100),\n"
        "             n_jobs=1, plots=False, print_table=False,\n"
        "             agents=('verified', 'track'), observers=('robust',))\n"
        "print(json.dumps([s['first_run'], len(s['runs'])]))\n"
    )
    r = _run(code, {"NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PCBFOPT_KERNELS": "background"})
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1]) == [True, 2]
    assert sum("compiling the numba kernels" in ln for ln in r.stderr.splitlines()) == 1, r.stderr


def test_background_compile_covers_both_dimensions_before_each_marker(tmp_path, monkeypatch):
    """The background process runs every group's workload on the 2-D and the 3-D built-in
    scenario before it marks the group ready (a 3-D script that found a group ready used to
    compile its kernels in the foreground: 72 s, silent)."""
    from pcbfopt import _compiled
    from pcbfopt.experiments import prepare

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(_compiled, "ENABLED", True)
    events: list = []
    monkeypatch.setattr(prepare, "WORKLOADS", {
        g: (lambda sc, g=g: events.append((g, sc.n))) for g in _compiled.GROUPS})
    monkeypatch.setattr(_compiled, "mark_ready", lambda g: events.append((g, "ready")))
    monkeypatch.setattr("os.nice", lambda k: 0)
    assert prepare.main() == 0
    assert events == [e for g in _compiled.GROUPS for e in ((g, 2), (g, 3), (g, "ready"))]


def test_a_step_chooses_each_pass_once(monkeypatch):
    """Dispatch per whole pass: one linearised ``solve_step`` asks the switch once for each pass
    it runs (the certificates' cloud pass, the cloud's geometry, the checks), never once per
    helper, so a group that becomes ready in the middle of a call cannot mix the two paths
    inside one pass."""
    import collections
    import sys as _sys

    import pcbfopt as po
    from pcbfopt.experiments.builtin import builtin_step

    sc = po.Scenario.default()
    z, pred, x, t, _ = builtin_step(sc)  # a cloud of many distinct points: the whole geometry
    po.solve_step(z, pred, sc, x, t)
    asked: collections.Counter = collections.Counter()
    real = _compiled.kernels

    def counting(name: str):
        asked[name] += 1
        return real(name)

    for mod in list(_sys.modules.values()):
        if getattr(mod, "__name__", "").startswith("pcbfopt") and getattr(
                mod, "kernels", None) is real:
            monkeypatch.setattr(mod, "kernels", counting)
    po.solve_step(z, pred, sc, x, t)
    assert asked["chebyshev"] == 1, asked
    assert max(asked.values()) == 1, asked
