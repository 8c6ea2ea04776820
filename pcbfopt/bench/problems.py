"""Problem sets of the solver benchmark: step programs saved as ``.npz``.

A *set* is a folder of :meth:`pcbfopt.program.cone.Program.save` files (the Program format,
read with :meth:`~pcbfopt.program.cone.Program.load`) plus an optional ``manifest.json``:

.. code-block:: json

    {"set": "n2-lin-seq", "kind": "cone", "description": "...", "generator": {...},
     "programs": [{"file": "000.npz", "expected": "feasible", "prev": null, "t": 0.0, ...}]}

``expected`` is the feasibility analyser's verdict on the program
(:func:`pcbfopt.analysis.feasibility.analyse_data`, ``program_feasible``) where it knows it, else
null; ``prev`` names the program of the previous control step (consecutive sets: a warm start
starts from the previous step's solution), null for the first step and for independent sets.
A folder without a manifest (the user's own programs) is read as one independent set named
after the folder, every ``*.npz`` a program of kind ``cone`` or ``qp`` by its content.

:func:`generate_sets` writes the built-in sets (method.md §5 programs along closed-loop runs of the
default scenario and its n = 3 variant, :func:`pcbfopt.experiments.builtin.simulated_states`):
privacy certified, linearised (track and privacy objectives, input box, interpolation
family, robust margin), sampled (K = 100 and 1000 rows of
:func:`pcbfopt.pcbf.sampled.sampled_rows`) and tight (when the builder knows it); exact cones
and their inscribed polytopes (m = 8, 32, 128 facets); consecutive and independent steps.
Files are stored deflated (``numpy.savez_compressed`` of exactly the arrays ``Program.save``
writes: the same format, a third of the size; checked on write).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.program.cone import Program

__all__ = ["ProblemEntry", "ProblemSet", "SetSpec", "SET_SPECS", "load_sets", "program_kind",
           "generate_sets", "save_program", "scenario_for"]

#: Rows of a QP above which a program is of kind ``qp-large`` (m = 128 polytopes, K = 1000).
LARGE_ROWS = 64


@dataclass(frozen=True)
class ProblemEntry:
    """One program of a set: its file and what is known about it."""

    set: str
    name: str
    path: Path
    expected: str | None = None  # "feasible" / "infeasible" (the analyser), or None
    prev: str | None = None  # name of the previous step's program (warm start), or None
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ProblemSet:
    """A named set of programs (a folder)."""

    name: str
    folder: Path
    kind: str
    description: str
    programs: tuple[ProblemEntry, ...]


def program_kind(p: Program) -> str:
    """``cone`` (second-order cones) or ``qp`` (linear constraints only), with ``-large`` when
    the program has more than :data:`LARGE_ROWS` linear rows (128-facet polytopes, the K = 100
    and 1000 sampled rows)."""
    rows = p.n_in + p.n_eq
    base = "cone" if p.cones else "qp"
    return f"{base}-large" if rows > LARGE_ROWS else base


def _read_set(folder: Path) -> ProblemSet:
    man = folder / "manifest.json"
    if man.is_file():
        try:
            data = json.loads(man.read_text())
        except json.JSONDecodeError as exc:
            raise ParameterError(f"{man}: not valid JSON ({exc})") from None
        name = str(data.get("set", folder.name))
        entries = []
        for rec in data.get("programs", []):
            f = folder / rec["file"]
            if not f.is_file():
                raise ParameterError(f"{man} lists {rec['file']!r}, which does not exist")
            entries.append(ProblemEntry(
                set=name, name=Path(rec["file"]).stem, path=f, expected=rec.get("expected"),
                prev=None if rec.get("prev") is None else Path(rec["prev"]).stem,
                meta={k: v for k, v in rec.items() if k not in ("file", "expected", "prev")}))
        return ProblemSet(name, folder, str(data.get("kind", "")), str(data.get("description", "")),
                          tuple(entries))
    files = sorted(folder.glob("*.npz"))
    kinds = {program_kind(Program.load(f)) for f in files}
    kind = kinds.pop() if len(kinds) == 1 else "mixed"
    return ProblemSet(folder.name, folder, kind, "user programs",
                      tuple(ProblemEntry(folder.name, f.stem, f) for f in files))


def load_sets(root: str | os.PathLike, names: Sequence[str] | None = None) -> list[ProblemSet]:
    """The sets under ``root``: each sub-folder holding ``.npz`` programs, or ``root`` itself
    when it holds them directly (a user's folder). ``names`` keeps only those sets (a
    ParameterError names the unknown ones)."""
    root = Path(root)
    if not root.is_dir():
        raise ParameterError.of("programs", str(root), "a folder of .npz programs (or of sets)")
    folders = [root] if any(root.glob("*.npz")) else sorted(
        p for p in root.iterdir() if p.is_dir() and any(p.glob("*.npz")))
    if not folders:
        raise ParameterError(f"{root} holds no .npz programs (nor sub-folders of them)")
    sets = [_read_set(f) for f in folders]
    if names:
        have = {s.name for s in sets}
        unknown = [n for n in names if n not in have]
        if unknown:
            raise ParameterError.of("set", unknown, "sets of " + str(root) + ": "
                                    + ", ".join(sorted(have)))
        sets = [s for s in sets if s.name in names]
    return sets


def save_program(p: Program, path: str | os.PathLike) -> None:
    """:meth:`Program.save`, deflated: the same arrays in ``numpy.savez_compressed``; the file
    is read back with :meth:`Program.load` and compared array by array."""
    path = Path(path)
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "p.npz"
        p.save(raw)
        with np.load(raw, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    np.savez_compressed(path, **arrays)
    back = Program.load(path)
    for name in ("P", "q", "A", "b", "G", "h", "lb", "ub"):
        if not np.array_equal(getattr(back, name), getattr(p, name)):
            raise AssertionError(f"{path}: {name} changed on the round trip")
    if len(back.cones) != len(p.cones):
        raise AssertionError(f"{path}: the cones changed on the round trip")


# ============================================================================ generation
def scenario_for(n: int) -> Any:
    """The default scenario (n = 2) or its n = 3 variant (start (−4, −3, −2), goal (6, 4, 2),
    as benchmarks/bench_certify.py)."""
    from pcbfopt.scenario import Scenario

    if n == 2:
        return Scenario.default()
    if n == 3:
        return Scenario.from_dict({"domain": {"n": 3}, "agent": {"x0": [-4.0, -3.0, -2.0]},
                                   "task": {"goal": [6.0, 4.0, 2.0]}})
    raise ParameterError.of("n", n, "2 or 3")


@dataclass(frozen=True)
class SetSpec:
    """How one built-in set is made.

    ``steps``: ``"seq"`` (consecutive steps of seed 0 from ``start``, warm-startable) or
    ``"ind"`` (steps drawn at random from runs of seeds 1..4, shuffled); ``overrides`` the
    builder options (:data:`pcbfopt.program.builder.OVERRIDES`); ``facets`` replaces the balls
    by their inscribed polytope; ``K`` the sampled rows.
    """

    name: str
    n: int
    count: int
    steps: str
    overrides: dict
    description: str
    facets: int | None = None
    K: int | None = None
    start: int = 0
    needs: str | None = None  # a builder privacy option that must exist ("tight")


def _specs() -> list[SetSpec]:
    lin = {"privacy": "linearised"}
    priv = {"privacy": "linearised", "objective": "privacy"}
    out = []
    for n, big in ((2, 1), (3, 0)):
        m = 40 if big else 24
        out += [
            SetSpec(f"n{n}-lin-seq", n, m, "seq", lin,
                    "linearised privacy, tracking objective; consecutive steps (cones)"),
            SetSpec(f"n{n}-linpriv-seq", n, m, "seq", priv,
                    "linearised privacy, privacy objective (P = 1e-3 I: constraints active); "
                    "consecutive steps (cones)"),
            SetSpec(f"n{n}-infeasible-ind", n, 24 if big else 16, "ind",
                    {"privacy": "certified"},
                    "certified privacy (empty certified ball) and linearised with the robust "
                    "margin (half-plane missing the envelope), half each; independent steps"),
        ]
        for fac in (8, 32, 128):
            out.append(SetSpec(f"n{n}-poly{fac}-ind", n, 20 if big else 14, "ind", priv,
                               f"the privacy-objective programs with each ball replaced by its "
                               f"inscribed polytope ({fac} facets); independent steps",
                               facets=fac))
        out += [
            SetSpec(f"n{n}-sampled100-seq", n, 20 if big else 14, "seq", {"privacy": "sampled"},
                    "privacy sampled, K = 100 scenario rows (method.md §6.4 step 1); "
                    "consecutive steps",
                    K=100),
            SetSpec(f"n{n}-sampled1000-ind", n, 10 if big else 8, "ind", {"privacy": "sampled"},
                    "privacy sampled, K = 1000 scenario rows; independent steps", K=1000),
            SetSpec(f"n{n}-tight-seq", n, 15 if big else 10, "seq", {"privacy": "tight"},
                    "privacy tight (method.md §6.3: the computed drop); consecutive steps",
                    needs="tight"),
        ]
        if big:
            out += [
                SetSpec("n2-box-ind", 2, 24, "ind", {**lin, "u_max": 0.8},
                        "linearised privacy with the input box |u_i| <= 0.8; independent steps"),
                SetSpec("n2-interp-ind", 2, 24, "ind", {**lin, "family": "interpolation"},
                        "linearised privacy, interpolation family (an equality and mu); "
                        "independent steps"),
            ]
    return out


#: The built-in sets, by name.
SET_SPECS: dict[str, SetSpec] = {s.name: s for s in _specs()}


def _privacy_choices() -> tuple[str, ...]:
    from pcbfopt.program import builder

    return tuple(builder._CHOICES["privacy"])


def _states(n: int, seed: int, cache: dict) -> list[tuple]:
    from pcbfopt.experiments.builtin import simulated_states

    key = (n, seed)
    if key not in cache:
        cache[key] = simulated_states(scenario_for(n), seed=seed, every=1)
    return cache[key]


def _program(spec: SetSpec, state: tuple, sc: Any, rng: np.random.Generator, i: int
             ) -> tuple[Program, str | None, dict]:
    """The program of one step, the analyser's verdict and its metadata."""
    from pcbfopt.analysis.feasibility import analyse_data
    from pcbfopt.program.builder import program_from_data, step_data

    z, pred, x, t = state
    ov = dict(spec.overrides)
    if spec.name.startswith(f"n{spec.n}-infeasible") and i % 2 == 1:
        ov = {"privacy": "linearised", "margin": "robust"}
    d = step_data(z, pred, sc, x, t, **ov)
    if spec.K is not None:
        from pcbfopt.pcbf.sampled import sampled_rows

        G, h, _ = sampled_rows(z, pred, sc, x, t, d.u_nom, rng, spec.K)
        d = dataclasses.replace(d, rows=(G, h))
    p = program_from_data(d)
    expected: str | None = None
    if spec.K is None:  # the analyser does not read the sampled rows
        feasible = analyse_data(d, thresholds=False).program_feasible
        expected = "feasible" if feasible else "infeasible"
    if spec.facets is not None:
        p = p.to_polytope(spec.facets)
        if expected == "feasible":  # the inscribed polytope is smaller: only "infeasible" carries
            expected = None
    meta = {"t": float(t), "privacy": d.privacy, "options": {k: v for k, v in ov.items()}}
    return p, expected, meta


def generate_sets(out: str | os.PathLike, names: Iterable[str] | None = None, *, seed: int = 0,
                  progress: Callable[[str], None] | None = print,
                  limit: int | None = None) -> list[str]:
    """Write the built-in sets (:data:`SET_SPECS`) under ``out`` (one folder each, with its
    manifest); returns the names written. A set whose privacy option the builder does not know
    yet (``needs``) is skipped with a message. Every random draw (the independent steps' choice,
    the sampled rows) comes from ``numpy.random.default_rng(seed)`` per set. ``limit`` caps the
    programs of each set (a quick look; the committed sets have none)."""
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise ParameterError.of("limit", limit, "None or an integer >= 1")
    out = Path(out)
    names = list(SET_SPECS) if names is None else list(names)
    unknown = [n for n in names if n not in SET_SPECS]
    if unknown:
        raise ParameterError.of("set", unknown, "one of " + ", ".join(SET_SPECS))
    choices = _privacy_choices()
    cache: dict = {}
    written = []
    for name in names:
        spec = SET_SPECS[name]
        if spec.needs is not None and spec.needs not in choices:
            if progress:
                progress(f"skip {name}: the builder has no privacy {spec.needs!r} yet")
            continue
        rng = np.random.default_rng([seed, sum(map(ord, name))])
        sc = scenario_for(spec.n)
        if limit is not None:
            spec = dataclasses.replace(spec, count=min(spec.count, limit))
        if spec.steps == "seq":
            states = _states(spec.n, 0, cache)[spec.start:spec.start + spec.count]
            picks = [(0, spec.start + j, s) for j, s in enumerate(states)]
        else:
            pool = [(s, k) for s in (1, 2, 3, 4) for k in range(len(_states(spec.n, s, cache)))]
            idx = rng.choice(len(pool), size=min(spec.count, len(pool)), replace=False)
            picks = [(pool[j][0], pool[j][1], _states(spec.n, pool[j][0], cache)[pool[j][1]])
                     for j in idx]
        folder = out / name
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("*.npz"):
            old.unlink()
        records = []
        prev = None
        for i, (s, k, state) in enumerate(picks):
            p, expected, meta = _program(spec, state, sc, rng, i)
            fname = f"{i:03d}.npz"
            save_program(p, folder / fname)
            records.append({"file": fname, "expected": expected,
                            "prev": prev if spec.steps == "seq" else None,
                            "seed": s, "step": k, **meta})
            prev = fname
        kinds = {program_kind(Program.load(folder / r["file"])) for r in records}
        manifest = {
            "set": name, "kind": kinds.pop() if len(kinds) == 1 else "mixed",
            "description": spec.description,
            "generator": {"n": spec.n, "steps": spec.steps, "overrides": spec.overrides,
                          "facets": spec.facets, "K": spec.K, "seed": seed,
                          "run": "pcbfopt.experiments.builtin.simulated_states (tracking "
                                 "controller), seeds 0 (seq) / 1-4 (ind)"},
            "programs": records,
        }
        (folder / "manifest.json").write_text(json.dumps(manifest, indent=1, default=_json))
        written.append(name)
        if progress:
            n_inf = sum(r["expected"] == "infeasible" for r in records)
            progress(f"{name}: {len(records)} programs ({n_inf} infeasible by the analyser)")
    return written


def _json(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)
