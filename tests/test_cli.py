"""The command line (method.md §10.4): keys, exit codes, one-line errors;
the commands run end to end."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import pcbfopt as po
from pcbfopt.cli import jsonable, main

SPEC_STEP_KEYS = (
    "H_lower b log_S_x log_S_r log_S_t log_S_joint chebyshev_center chebyshev_radius psi L "
    "kappa A1 B1 Delta_b Delta_r Delta_tot alpha alpha_thm2 delta_f mu_max mu_interval "
    "privacy_radius envelope_center envelope_radius feasible reasons status u mu backend "
    "solve_time_s conditional_on_y0"
).split()


@pytest.fixture(scope="module")
def saved_step(tmp_path_factory):
    """A belief after a few observer steps along the reference, saved as method.md §10.3's .npz."""
    d = tmp_path_factory.mktemp("cli")
    sc = po.Scenario.default().with_(observer={"N": 300, "N0": 150})
    (d / "s.toml").write_text(sc.to_toml())
    rng = np.random.default_rng(0)
    z = po.Belief.initial(sc, sc.agent.x0, rng)
    for k in range(1, 6):
        z = po.step(z, sc.reference(k * sc.dt) + 0.05 * rng.standard_normal(2), sc, rng)
    z.save(d / "z.npz")
    x = sc.reference(0.5)
    return d, sc, z, x


def run_cli(args, capsys):
    rc = main(args)
    out, err = capsys.readouterr()
    return rc, out, err


def test_step_json_has_every_spec_key(saved_step, capsys):
    d, sc, z, x = saved_step
    args = [
        "step",
        "--scenario",
        str(d / "s.toml"),
        "--belief",
        str(d / "z.npz"),
        "--state",
        *map(str, x),
        "--time",
        "0.5",
        "--json",
    ]
    rc, out, err = run_cli(args, capsys)
    assert rc == 0, err
    obj = json.loads(out)
    missing = [k for k in SPEC_STEP_KEYS if k not in obj]
    assert not missing
    assert obj["backend"] == "clarabel" and obj["conditional_on_y0"] is True
    assert isinstance(obj["reasons"], list) and isinstance(obj["chebyshev_center"], list)
    # independent check: the JSON's certificate values are those of the library call
    pred = po.predict(z, sc, np.random.default_rng(sc.simulate.seed))
    c = po.certificates(z, pred, sc, x=x, t=0.5)
    assert obj["b"] == pytest.approx(c.b) and obj["psi"] == pytest.approx(c.psi)
    np.testing.assert_allclose(obj["chebyshev_center"], c.chebyshev_center)
    if obj["status"] == "optimal":
        u = np.array(obj["u"])
        # the returned u keeps the tracking envelope (method.md §5)
        p = x + sc.dt * u
        assert np.linalg.norm(p - np.array(obj["envelope_center"])) <= (
            obj["envelope_radius"] + 1e-6
        )


def test_step_text_output_and_other_backend(saved_step, capsys):
    d, sc, z, x = saved_step
    args = [
        "step",
        "--belief",
        str(d / "z.npz"),
        "--scenario",
        str(d / "s.toml"),
        "--state",
        *map(str, x),
        "--time",
        "0.5",
    ]
    backend = "daqp" if "daqp" in po.solvers.available() else "clarabel"
    rc, out, err = run_cli([*args, "--backend", backend], capsys)
    assert rc == 0, err
    assert f"backend: {backend}" in out


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"belief": "missing.npz"}, "missing.npz"),
        ({"belief": "junk.npz"}, "junk.npz"),
        ({"state": ["1.0"]}, "--state"),
        ({"state": ["1.0", "nan"]}, "--state"),
        ({"time": "-1"}, "--time"),
        ({"backend": "nope"}, "nope"),
        ({"scenario": "bad.toml"}, "bad.toml"),
    ],
)
def test_bad_input_gives_exit_2_and_one_line(saved_step, capsys, change, needle):
    d, sc, z, x = saved_step
    (d / "junk.npz").write_text("not a zip")
    (d / "bad.toml").write_text("[observer]\nN = -1\n")
    opts = {
        "belief": str(d / "z.npz"),
        "state": list(map(str, x)),
        "time": "0.5",
        "scenario": str(d / "s.toml"),
        "backend": None,
    }
    opts.update(change)
    if opts["belief"] in ("missing.npz", "junk.npz"):
        opts["belief"] = str(d / opts["belief"])
    if opts["scenario"] == "bad.toml":
        opts["scenario"] = str(d / "bad.toml")
    args = [
        "step",
        "--scenario",
        opts["scenario"],
        "--belief",
        opts["belief"],
        "--state",
        *opts["state"],
        "--time",
        opts["time"],
        "--json",
    ]
    if opts["backend"]:
        args += ["--backend", opts["backend"]]
    rc, out, err = run_cli(args, capsys)
    assert rc == 2
    # --json: stdout is one JSON document also on bad input, the error's message in it
    assert json.loads(out) == {"error": err.strip().split("error: ", 1)[1], "command": "step"}
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


def test_feasibility_text_and_json(saved_step, capsys):
    d, sc, z, x = saved_step
    base = [
        "feasibility",
        "--scenario",
        str(d / "s.toml"),
        "--belief",
        str(d / "z.npz"),
        "--state",
        *map(str, x),
        "--time",
        "0.5",
        "--beta",
        "2.0",
    ]
    rc, out, err = run_cli([*base, "--json"], capsys)
    assert rc == 0, err
    rep = json.loads(out)
    assert "feasible" in rep and "checks" in rep and "reasons" in rep
    rc, out, err = run_cli(base, capsys)
    assert rc == 0 and len(out.strip()) > 40


def test_backends_lists_installed_with_capabilities(capsys):
    rc, out, err = run_cli(["backends", "--json"], capsys)
    assert rc == 0
    rows = {r["name"]: r for r in json.loads(out)}
    assert rows["clarabel"]["cones"] is True and rows["clarabel"]["installed"] is True
    for name in po.solvers.available():
        assert rows[name]["installed"]
    rc, out, _ = run_cli(["backends"], capsys)
    assert "clarabel" in out and "cones" in out


def test_audit_and_map_commands_write_results(tmp_path, saved_step, capsys):
    d, sc, z, x = saved_step
    rc, out, err = run_cli(
        [
            "map",
            "--scenario",
            str(d / "s.toml"),
            "--belief",
            str(d / "z.npz"),
            "--state",
            *map(str, x),
            "--time",
            "0.5",
            "--betas",
            "0.5",
            "20",
            "30",
            "--rhos",
            "0.05",
            "3",
            "30",
            "--privacy",
            "certified",
            "--out",
            str(tmp_path / "map"),
            "--quiet",
            "--jobs",
            "1",
        ],
        capsys,
    )
    assert rc == 0, err
    with np.load(tmp_path / "map" / "map.npz") as m:
        assert m["verdict"].shape in ((30, 30),)
    assert (tmp_path / "map" / "map.png").stat().st_size > 1000


def test_bench_script_suites_need_the_benchmarks_folder(tmp_path, capsys):
    rc, out, err = run_cli(["bench", "report", "--suite", "observer", "--out", str(tmp_path)],
                           capsys)
    assert rc == 2 and "benchmark scripts" in err and "runs anywhere" in err
    rc, out, err = run_cli(["bench", "report", "--out", str(tmp_path)], capsys)
    assert rc == 2 and "holds no rows" in err  # the programs suite: nothing run yet


def test_jsonable_turns_non_finite_into_null():
    obj = jsonable({"a": np.array([1.0, np.inf]), "b": np.float64("nan"), "c": (np.int64(3),)})
    assert obj == {"a": [1.0, None], "b": None, "c": [3]}
    json.dumps(obj)


def test_console_script_entry_point_runs():
    r = subprocess.run(
        [sys.executable, "-m", "pcbfopt.cli", "--help"], capture_output=True, text=True, check=False
    )
    assert r.returncode == 0
    for cmd in (
        "demo",
        "simulate",
        "step",
        "feasibility",
        "map",
        "mc",
        "audit",
        "bench",
        "backends",
    ):
        assert cmd in r.stdout


def test_pcbfopt_demo_command_writes_images(tmp_path):
    """The main job itself, through the installed console script (one seed to keep CI short)."""
    import shutil

    exe = shutil.which("pcbfopt")
    cmd = [exe] if exe else [sys.executable, "-m", "pcbfopt.cli"]
    out = tmp_path / "demo"
    r = subprocess.run(
        [*cmd, "demo", "--seeds", "1", "--quiet", "--out", str(out)],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert "| observer | agent |" in r.stdout
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) >= 5
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, p.name


# --------------------------------------------------------------------------- no arguments
@pytest.fixture(scope="module")
def builtin_run():
    """The built-in run rebuilt through the API, independently of
    pcbfopt.experiments.builtin.builtin_step:
    the default scenario's seeded tracking run with every step's belief kept."""
    from pcbfopt.experiments import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = po.Scenario.default()
    seed = sc.simulate.seed
    K = int(round(sc.horizon / sc.dt))
    res = simulate(sc, SimulationSettings(controller="track", seed=seed, horizon=sc.horizon),
                   snapshot_times=[k * sc.dt for k in range(K)])
    return sc, seed, res


def test_feasibility_without_arguments_runs_on_the_builtin_run(builtin_run, tmp_path,
                                                               monkeypatch, capsys):
    sc, seed, res = builtin_run
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(["feasibility"], capsys)
    assert rc == 0, err
    # it says what it ran on, and writes where the demo writes (pcbfopt-out/)
    assert "built-in scenario" in err and "t_k = 5 s" in err and "seed 0" in err
    d = tmp_path / "pcbfopt-out" / "feasibility"
    doc = json.loads((d / "feasibility.json").read_text())
    assert (d / "feasibility.txt").read_text().strip() == out.strip()
    # independent reconstruction: the run's belief at t*/2 = 5 s (step 50), analysed directly
    k = 50
    tk, z = res.snapshots[k]
    assert tk == pytest.approx(5.0)
    x = res.vector("x")[k]
    pred = po.predict(z, sc, np.random.default_rng(seed))
    ref = jsonable(po.analyse(z, pred, sc, x=x, t=tk).to_dict())
    ran_on = doc.pop("ran_on")
    assert doc == ref
    assert ran_on["t"] == pytest.approx(5.0) and ran_on["seed"] == seed
    assert ran_on["N"] == sc.observer.N and ran_on["scenario"] == "built-in"
    np.testing.assert_array_equal(ran_on["x"], x)
    zz = po.Belief.load(d / "belief.npz")
    for f in ("x", "r", "t", "xhat", "P", "logw"):
        np.testing.assert_array_equal(getattr(zz, f), getattr(z, f))
    # with arguments it behaves as before: the saved belief gives the same report, no files
    rc, out2, err2 = run_cli(["feasibility", "--belief", str(d / "belief.npz"), "--state",
                              *map(repr, x.tolist()), "--time", "5.0"], capsys)
    assert rc == 0 and out2 == out and "built-in" not in err2
    assert sorted(p.name for p in (tmp_path / "pcbfopt-out").iterdir()) == ["feasibility"]
    # --time picks another step of the same run; --json carries ran_on
    rc, out3, err3 = run_cli(["feasibility", "--time", "2", "--json", "--out",
                              str(tmp_path / "f2")], capsys)
    assert rc == 0, err3
    doc3 = json.loads(out3)
    tk, z = res.snapshots[20]
    x = res.vector("x")[20]
    pred = po.predict(z, sc, np.random.default_rng(seed))
    assert doc3.pop("ran_on")["t"] == pytest.approx(2.0)
    assert doc3 == jsonable(po.analyse(z, pred, sc, x=x, t=tk).to_dict())


@pytest.mark.parametrize("args, needle", [
    (["--state", "1", "1"], "--state"),
    (["--belief", "z.npz"], "--belief"),
    (["--time", "12"], "--time"),
    (["--time", "-1"], "--time"),
])
def test_feasibility_partial_arguments_are_refused(args, needle, tmp_path, monkeypatch,
                                                   capsys):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(["feasibility", *args], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]
    assert not (tmp_path / "pcbfopt-out").exists()


def test_map_without_arguments_maps_the_builtin_run(builtin_run, tmp_path, monkeypatch,
                                                    capsys):
    sc, seed, res = builtin_run
    monkeypatch.chdir(tmp_path)
    grid = ["--betas", "0.5", "40", "4", "--rhos", "0.05", "2", "3", "--jobs", "1"]
    rc, out, err = run_cli(["map", *grid, "--quiet"], capsys)
    assert rc == 0, err
    assert "built-in scenario" in err and f"the {len(res.snapshots)} steps" in err
    d = tmp_path / "pcbfopt-out" / "map"
    for f in ("map.npz", "map.png", "program.png"):
        assert (d / f).stat().st_size > 0
    from pcbfopt.analysis.maps import FeasibilityMap, MapGrid, feasibility_map, trajectory_map

    m = FeasibilityMap.load_npz(d / "map.npz")
    assert m.meta["ran_on"]["steps"] == len(res.snapshots) and m.n_states == len(res.snapshots)
    # independent reconstruction: every step of the run, one generator for the predictions
    rng = np.random.default_rng(seed)
    X = res.vector("x")
    states = [(z, po.predict(z, sc, rng), X[k], tk) for k, (tk, z) in enumerate(res.snapshots)]
    betas, rhos = np.linspace(0.5, 40, 4), np.linspace(0.05, 2, 3)
    ref = trajectory_map(states, sc, grid=MapGrid(betas=betas, rhos=rhos))
    np.testing.assert_array_equal(m.verdict, ref.verdict)
    np.testing.assert_array_equal(m.program, ref.program)
    assert 0 < m.program.mean() < 1  # the grid spans cells with and without a program
    # --time alone: the one-step map of that step of the run
    rc, out, err = run_cli(["map", *grid, "--time", "5", "--quiet", "--out", "one"], capsys)
    assert rc == 0, err
    assert "t_k = 5 s" in err
    m1 = FeasibilityMap.load_npz(tmp_path / "one" / "map.npz")
    tk, z = res.snapshots[50]
    pred = po.predict(z, sc, np.random.default_rng(seed))
    ref1 = feasibility_map(z, pred, sc, X[50], tk, grid=MapGrid(betas=betas, rhos=rhos))
    np.testing.assert_array_equal(m1.verdict, ref1.verdict)
    for k in ref1.margins:
        np.testing.assert_array_equal(m1.margins[k], ref1.margins[k])
