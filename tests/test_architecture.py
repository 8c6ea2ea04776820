"""The house rules of docs/architecture.md, checked on the code itself.

- the import graph of pcbfopt's modules (every ``import``, also inside functions and under
  ``TYPE_CHECKING``) has no cycle;
- every import goes down the pipeline: a module imports only modules of its own layer or
  below (LAYERS, the order of docs/architecture.md's module map);
- no module is over ~900 lines;
- docs/architecture.md's module map lists exactly the modules that exist.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "pcbfopt"
SOLVERS = ROOT / "solvers"

#: Layers, bottom up; a module may import from its own layer and the layers below it.
LAYERS: list[tuple[str, ...]] = [
    ("pcbfopt.errors", "pcbfopt._optional", "pcbfopt._lazy"),
    ("pcbfopt.params", "pcbfopt.scenario"),
    ("pcbfopt._compiled",),
    ("pcbfopt.observer",),
    ("pcbfopt.leakage",),
    ("pcbfopt.pcbf",),
    ("pcbfopt.program.polytope", "pcbfopt.program.checks", "pcbfopt.program.cone",
     "pcbfopt.program.duals", "pcbfopt.program.solution", "pcbfopt.program.farkas",
     "pcbfopt.program.builder"),
    ("pcbfopt.solvers",),
    ("pcbfopt.program.dispatch",),
    ("pcbfopt.program.fast_path", "pcbfopt.program.solve", "pcbfopt.program.sampled",
     "pcbfopt.program.deadline", "pcbfopt.program.warm"),
    ("pcbfopt.analysis",),
    ("pcbfopt.experiments",),
    ("pcbfopt.bench", "pcbfopt.cli", "pcbfopt"),
]


def _modules() -> dict[str, Path]:
    mods = {}
    for base, name in ((PKG, "pcbfopt"), (SOLVERS, "pcbfopt.solvers")):
        for p in sorted(base.rglob("*.py")):
            rel = p.relative_to(base).with_suffix("")
            if base is PKG and rel.parts[0] == "solvers":  # a developer's symlink, if any
                continue
            parts = [x for x in rel.parts if x != "__init__"]
            mods[".".join([name, *parts])] = p
    return mods


MODULES = _modules()


def _layer(mod: str) -> int:
    best, rank = -1, None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if (mod == prefix or mod.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank is not None, f"{mod} is in no layer of LAYERS"
    return rank


def _imports(mod: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            subs = [f"{base}.{a.name}" for a in node.names]
            # ``from pkg import submodule`` depends on the submodule (pkg's __init__ is a
            # docstring); ``from module import name`` on the module
            names = subs if any(s in MODULES for s in subs) else [base]
        else:
            continue
        for n in names:
            while n and n not in MODULES:
                n = n.rpartition(".")[0]
            if n and n != mod and n.startswith("pcbfopt"):
                out.add(n)
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def test_every_module_is_in_a_layer():
    for m in MODULES:
        _layer(m)


def test_imports_go_down_the_pipeline():
    up = [(m, d) for m, deps in GRAPH.items() for d in deps
          if _layer(d) > _layer(m) and not d == "pcbfopt"]
    assert not up, "imports against the pipeline: " + ", ".join(f"{m} -> {d}" for m, d in up)


def test_no_import_cycle():
    # a package imports its own modules only through __init__ (docstrings here: none do)
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m: str, stack: list[str]) -> bool:
        state[m] = 1
        for d in sorted(GRAPH.get(m, ())):
            if d == "pcbfopt" or (m.startswith(d + ".") and d != m):
                # a parent package's own __init__ (the lazy public API) is not a dependency
                continue
            if state.get(d) == 1:
                cycle.extend(stack[stack.index(d):] + [m, d] if d in stack else [m, d])
                return True
            if state.get(d) is None and visit(d, stack + [m]):
                return True
        state[m] = 2
        return False

    for m in sorted(GRAPH):
        if state.get(m) is None and visit(m, []):
            break
    assert not cycle, "import cycle: " + " -> ".join(cycle)


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_no_module_is_too_big(mod):
    lines = MODULES[mod].read_text().count("\n")
    assert lines <= 900, f"{mod}: {lines} lines (split it along the paper's sections)"


def test_architecture_doc_lists_every_module():
    doc = (ROOT / "docs" / "architecture.md").read_text()
    listed = set(re.findall(r"`(pcbfopt(?:\.[a-z_0-9]+)+|solvers/[a-z_0-9]+\.py)`", doc))
    listed = {("pcbfopt.solvers." + x[len("solvers/"):-3]).replace(".__init__", "")
              if x.startswith("solvers/") else x for x in listed}
    have = {m for m in MODULES if m != "pcbfopt"}
    assert sorted(have - listed) == [], "modules missing from docs/architecture.md"
    assert sorted(listed - have) == [], "docs/architecture.md lists modules that do not exist"


def test_pyproject_ships_every_subpackage():
    """A plain ``pip install .`` installs only the packages pyproject lists."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"])
    have = {"pcbfopt." + ".".join(p.parent.relative_to(PKG).parts)
            for p in PKG.rglob("__init__.py")
            if p.parent != PKG and p.parent.relative_to(PKG).parts[0] != "solvers"}
    assert {"pcbfopt", "pcbfopt.solvers"} | have == listed


def test_every_public_name_resolves():
    """``po.<name>`` for every name of ``pcbfopt.__all__`` (the lazy table must follow the
    modules when code moves; method.md §1's names are fixed)."""
    import pcbfopt as po

    spec_a = {"Scenario", "Belief", "predict", "update", "resample", "step", "lower_bound",
              "barrier", "upper_bound", "exact_kl", "chebyshev_center", "certificates",
              "build_step", "solve_step", "Program", "solvers", "analyse", "certify",
              "verify_step", "psi", "kappa_n", "increment_bound", "E_pi_gamma", "Delta_b",
              "Delta_r", "mu_max", "mu_interval"}
    assert spec_a <= set(po.__all__)
    broken = []
    for name in po.__all__:
        try:
            getattr(po, name)
        except Exception as exc:  # noqa: BLE001 - collect every broken name
            broken.append(f"{name}: {type(exc).__name__}: {exc}")
    assert not broken, broken


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "benchmarks").glob("*.py")))
def test_benchmark_scripts_import(script):
    """The benchmarks are not run by the suite (minutes each); their imports are, so that a
    moved module cannot break one silently."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"_bench_{script[:-3]}",
                                                  ROOT / "benchmarks" / script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert script.startswith("bench_") <= callable(getattr(mod, "main", None)), script
