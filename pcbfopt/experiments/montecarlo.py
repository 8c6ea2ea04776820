"""Monte-Carlo checks of the paper's probability claims in closed loop (issue 5 item 3).

M seeded closed-loop episodes (:func:`pcbfopt.experiments.simulate.simulate` with
``certify_modes``) are run
in parallel (joblib; or a Dask cluster with ``scheduler=ADDRESS``); each logs, per step and per
certificate mode (paper, sound), the barrier b(z_k), b(z♯_k), b(z_{k+1}) and the certificates
Δ_b (at the applied u_k, before y) and Δ_r (at the realised z♯_k). From them:

| estimate | event | claimed probability |
|---|---|---|
| ``lemma1`` | b(z♯_k) ≥ b(z_k) − Δ_b,k (Lemma 1) | ≥ 1 − δ1 |
| ``lemma2`` | b(z_{k+1}) ≥ b(z♯_k) − Δ_r,k, steps with resampling (Lemma 2) | ≥ 1 − δ2 |
| ``step`` | b(z_{k+1}) ≥ b(z_k) − Δ_tot,k (the composite one-step bound) | ≥ 1 − δ_f |
| ``pcbf`` | b(z_{k+1}) ≥ α b(z_k), α the scenario's (the PCBF condition) | ≥ 1 − δ_f |
| ``thm2`` | b(z_{k+1}) ≥ α_thm2 b(z_k), steps with b(z_k) ≥ β > Δ_tot (Theorem 2) | ≥ 1 − δ_f |
| ``horizon`` | b(z_H) ≥ b(z_0) − Σ_k Δ_tot,k, one draw per episode (SPEC §D) | ≥ (1 − δ_f)^H |

Every inequality is judged with a rounding slack of 1e-9 (1 + |b(z_k)|) (a frozen belief has
Δ_b = 0 while b moves by 1e-14). Per-step events are pooled over steps and episodes. This is
sound: each step's event has conditional failure probability ≤ δ given the past (that is what
the lemmas claim, pointwise in z), so the number of failures is stochastically dominated by a
binomial and the Clopper–Pearson bound on the pooled frequency is conservative. A claim
*holds* when the one-sided lower Clopper–Pearson bound (confidence 95 %) is ≥ the claimed
probability, *fails* when the one-sided upper bound is below it, and is *inconclusive*
otherwise.

Results are resumable: each chunk of episodes is written to ``out_dir/chunk_<i>.npz`` (with the
configuration's fingerprint) and skipped when it is already there.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import beta as _beta

from pcbfopt.errors import ParameterError
from pcbfopt.params import check_choice
from pcbfopt.scenario import Scenario

__all__ = [
    "clopper_pearson",
    "Estimate",
    "MCResult",
    "episode_seed",
    "episode_events",
    "run_episodes",
    "estimates_from_events",
    "context_from_events",
    "run_mc",
]

MODES = ("sound", "paper")
_RTOL = 1e-9  # events are judged with slack 1e-9 (1 + |b(z_k)|) against rounding


# --------------------------------------------------------------------------- statistics
def clopper_pearson(
    k: int, n: int, confidence: float = 0.95, side: str = "two"
) -> tuple[float, float]:
    """Clopper–Pearson interval for a binomial proportion (k successes in n trials).

    ``side="two"``: the central interval with α/2 in each tail; ``"lower"``: (lo, 1) with the
    one-sided lower bound lo = Beta⁻¹(α; k, n − k + 1) (0 when k = 0); ``"upper"``: (0, hi) with
    hi = Beta⁻¹(1 − α; k + 1, n − k) (1 when k = n). α = 1 − confidence.
    """
    for name, v in (("k", k), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ParameterError.of(name, v, "an integer")
    k, n = int(k), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ParameterError.of("k", k, f"0 <= k <= n with n >= 1 (n = {n})")
    if not 0.0 < float(confidence) < 1.0:
        raise ParameterError.of("confidence", confidence, "a number in (0, 1)")
    check_choice("side", side, ("two", "lower", "upper"))
    a = 1.0 - float(confidence)
    tail = a / 2.0 if side == "two" else a
    lo = 0.0 if k == 0 else float(_beta.ppf(tail, k, n - k + 1))
    hi = 1.0 if k == n else float(_beta.ppf(1.0 - tail, k + 1, n - k))
    if side == "lower":
        return lo, 1.0
    if side == "upper":
        return 0.0, hi
    return lo, hi


@dataclass(frozen=True)
class Estimate:
    """One Monte-Carlo estimate of a claimed probability.

    ``lower``/``upper`` are the one-sided Clopper–Pearson bounds at ``confidence``;
    ``verdict`` is ``"holds"`` (lower ≥ bound), ``"fails"`` (upper < bound) or
    ``"inconclusive"``; with no trials it is ``"no draws"``.
    """

    name: str
    mode: str
    controller: str
    claim: str
    successes: int
    trials: int
    bound: float
    confidence: float = 0.95
    note: str = ""

    @property
    def p_hat(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    @property
    def lower(self) -> float:
        if not self.trials:
            return float("nan")
        return clopper_pearson(self.successes, self.trials, self.confidence, "lower")[0]

    @property
    def upper(self) -> float:
        if not self.trials:
            return float("nan")
        return clopper_pearson(self.successes, self.trials, self.confidence, "upper")[1]

    @property
    def verdict(self) -> str:
        if not self.trials:
            return "no draws"
        if self.lower >= self.bound:
            return "holds"
        if self.upper < self.bound:
            return "fails"
        return "inconclusive"

    def row(self) -> dict[str, Any]:
        return {
            "estimate": self.name,
            "mode": self.mode,
            "controller": self.controller,
            "claim": self.claim,
            "successes": self.successes,
            "trials": self.trials,
            "p_hat": self.p_hat,
            "cp_lower": self.lower,
            "cp_upper": self.upper,
            "bound": self.bound,
            "verdict": self.verdict,
            "note": self.note,
        }


# --------------------------------------------------------------------------- episodes
def episode_seed(root: int, e: int) -> int:
    """Integer seed of episode e: 64 bits drawn from ``SeedSequence([root, e])``."""
    s = np.random.SeedSequence([int(root), int(e)]).generate_state(2, np.uint32)
    return int(s[0]) << 32 | int(s[1])


def episode_events(
    sc: Scenario,
    seed: int,
    *,
    controller: str = "track",
    horizon: float = 1.0,
    observer: str | None = None,
    mu: float | None = None,
    modes: Sequence[str] = MODES,
    backend: str | None = None,
) -> dict[str, np.ndarray]:
    """Run one closed-loop episode and return its event indicators (see the module table).

    Returns a dict with, per mode m, ``"<event>_<m>"`` boolean arrays over the steps where the
    event is defined (for ``lemma2`` the resampling steps, for ``thm2`` the steps in C^β with
    β > Δ_tot), and ``"horizon_<m>"`` (one boolean), ``"H_steps"``, and the margins
    ``"lemma1_margin_<m>"`` (b(z♯) − b(z) + Δ_b, ≥ 0 on the event).
    """
    from pcbfopt.experiments.simulate import simulate

    res = simulate(
        sc,
        controller=controller,
        seed=seed,
        observer=observer,
        horizon=horizon,
        exact_kl_every=0,
        mu=mu,
        certify_modes=tuple(modes),
        backend=backend,
    )
    return _events_from_log(res.log, sc, modes)


def _events_from_log(log: dict[str, np.ndarray], sc: Scenario, modes) -> dict[str, np.ndarray]:
    """Event indicators of one episode's log (rows k = 0 … H; step k is row k → row k+1).

    A step enters an estimate only where its certificates are defined (finite): Lemma 1 where
    Δ_b is, Lemma 2 on resampling steps where Δ_r is (it is undefined for a random resampling
    scheme, SPEC §D), the one-step bound where both are; the horizon event only when every step
    is certified. ``uncertified_<m>`` counts the steps left out.
    """
    out: dict[str, np.ndarray] = {}
    alpha = sc.privacy.alpha
    beta = sc.privacy.beta
    resampled = log["resampled"][1:] > 0.5
    K = log["t"].size - 1
    out["H_steps"] = np.array([K])
    for m in modes:
        b = log[f"b_{m}"]
        bs = log[f"b_sharp_{m}"][1:]
        Db = log[f"Delta_b_{m}"][:-1]
        Dr = np.where(resampled, log[f"Delta_r_{m}"][:-1], 0.0)
        b0, b1 = b[:-1], b[1:]
        tot = Db + Dr
        # rounding slack: a frozen belief has Δ = 0 and b moving by 1e-14
        tol = _RTOL * (1.0 + np.abs(b0))
        ok_b = np.isfinite(Db)
        ok_r = np.isfinite(Dr)
        ok = ok_b & ok_r
        with np.errstate(invalid="ignore"):
            out[f"lemma1_{m}"] = (bs >= b0 - Db - tol)[ok_b]
            out[f"lemma1_margin_{m}"] = (bs - b0 + Db)[ok_b]
            out[f"lemma1_k_{m}"] = np.arange(K)[ok_b]  # step index, for attributing failures
            Dp = log.get(f"Delta_b_proof_{m}")
            if Dp is not None:
                Dp = Dp[:-1]
                okp = np.isfinite(Dp)
                out[f"lemma1proof_{m}"] = (bs >= b0 - Dp - tol)[okp]
            out[f"Delta_b_{m}"] = Db[ok_b]
            out[f"Delta_r_{m}"] = Dr[resampled & ok_r]
            out[f"b_{m}"] = b0
            out[f"lemma2_{m}"] = (b1 >= bs - Dr - tol)[resampled & ok_r]
            out[f"step_{m}"] = (b1 >= b0 - tot - tol)[ok]
            out[f"pcbf_{m}"] = b1 >= alpha * b0 - tol
            if beta is not None:
                a2 = log[f"alpha_thm2_{m}"][:-1]
                inside = ok & (b0 >= beta) & (beta > tot)
                out[f"thm2_{m}"] = (b1 >= a2 * b0 - tol)[inside]
            else:
                out[f"thm2_{m}"] = np.zeros(0, dtype=bool)
            if np.all(ok):
                out[f"horizon_{m}"] = np.array([b[-1] >= b[0] - np.sum(tot) - K * tol[0]])
            else:
                out[f"horizon_{m}"] = np.zeros(0, dtype=bool)
        out[f"uncertified_{m}"] = np.array([int(np.sum(~ok))])
    return out


def _fingerprint(sc: Scenario, opts: dict) -> str:
    text = sc.to_toml() + json.dumps(opts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _run_chunk(sc: Scenario, seeds: list[int], opts: dict) -> dict[str, np.ndarray]:
    evs = [episode_events(sc, s, **opts) for s in seeds]
    out: dict[str, np.ndarray] = {}
    for key in evs[0]:
        out[key] = np.concatenate([e[key] for e in evs])
    # per-episode lengths of the pooled arrays are not needed: counts are additive
    return out


def run_episodes(
    sc: Scenario,
    episodes: int,
    *,
    seed: int = 0,
    chunk: int = 50,
    n_jobs: int | None = None,
    out_dir: str | Path | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    **opts: Any,
) -> dict[str, np.ndarray]:
    """Run ``episodes`` closed-loop episodes in chunks, in parallel, resumably.

    Parameters
    ----------
    episodes : number of episodes M; episode e has seed :func:`episode_seed` (seed, e).
    chunk : episodes per chunk (one joblib task, one file).
    n_jobs : joblib workers (default: all cores).
    out_dir : where ``chunk_<i>.npz`` files go; an existing chunk with the same configuration
        fingerprint is loaded instead of run (resume). None: nothing is written.
    scheduler : address of a Dask distributed scheduler; the chunks then run on that cluster
        (``joblib.parallel_config(backend="dask")``).
    progress : tqdm bar over chunks.
    opts : passed to :func:`episode_events` (controller, horizon, observer, mu, modes, backend).

    Returns
    -------
    The concatenated event arrays of all episodes.
    """
    for name, v, lo in (("episodes", episodes, 1), ("chunk", chunk, 1)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise ParameterError.of(name, v, f"an integer >= {lo}")
    if "controller" in opts:
        from pcbfopt.params import CONTROLLERS

        check_choice("controller", opts["controller"], CONTROLLERS)
    fp = _fingerprint(sc, {"seed": seed, "chunk": chunk, **opts})
    starts = list(range(0, int(episodes), int(chunk)))
    todo: list[int] = []
    results: dict[int, dict[str, np.ndarray]] = {}
    d = None
    if out_dir is not None:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        for i, s0 in enumerate(starts):
            f = d / f"chunk_{i:05d}.npz"
            if f.exists():
                with np.load(f, allow_pickle=False) as data:
                    ok = str(data["_fingerprint"]) == fp and int(data["_size"]) == min(
                        chunk, episodes - s0
                    )
                    if ok:
                        results[i] = {k: data[k] for k in data.files if not k.startswith("_")}
                        continue
            todo.append(i)
    else:
        todo = list(range(len(starts)))

    def seeds_of(i: int) -> list[int]:
        s0 = starts[i]
        return [episode_seed(seed, e) for e in range(s0, min(s0 + chunk, episodes))]

    if todo:
        from joblib import Parallel, delayed

        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(starts), initial=len(starts) - len(todo), desc="mc chunks")

        def consume(gen) -> None:
            for i, r in zip(todo, gen, strict=True):
                results[i] = r
                if d is not None:
                    np.savez(
                        d / f"chunk_{i:05d}.npz",
                        _fingerprint=np.array(fp),
                        _size=np.array(len(seeds_of(i))),
                        **r,
                    )
                if bar is not None:
                    bar.update(1)

        jobs = (delayed(_run_chunk)(sc, seeds_of(i), opts) for i in todo)
        try:
            if scheduler is not None:
                from dask.distributed import Client
                from joblib import parallel_config

                with Client(scheduler), parallel_config(backend="dask"):
                    consume(Parallel(return_as="generator")(jobs))
            elif n_jobs == 1 or len(todo) == 1:
                consume(_run_chunk(sc, seeds_of(i), opts) for i in todo)
            else:
                consume(Parallel(n_jobs=n_jobs or -1, return_as="generator")(jobs))
        finally:
            if bar is not None:
                bar.close()
    keys = results[0].keys()
    return {k: np.concatenate([results[i][k] for i in range(len(starts))]) for k in keys}


# --------------------------------------------------------------------------- estimates
_CLAIMS = {
    "lemma1": "Lemma 1: b(z♯) ≥ b(z) − Δ_b",
    "lemma1proof": "Lemma 1 with the proof's Δ_b = A1 + (1−μ)B1",
    "lemma2": "Lemma 2: b(z') ≥ b(z♯) − Δ_r (resampling steps)",
    "step": "one step: b(z') ≥ b(z) − Δ_tot",
    "pcbf": "PCBF: b(z') ≥ α b(z), α of the scenario",
    "thm2": "Theorem 2: b(z') ≥ α_thm2 b(z) on C^β, β > Δ_tot",
    "horizon": "horizon: b(z_H) ≥ b(z_0) − Σ Δ_tot,k",
}


def estimates_from_events(
    events: dict[str, np.ndarray],
    sc: Scenario,
    *,
    controller: str = "",
    modes: Sequence[str] = MODES,
    confidence: float = 0.95,
    note: str = "",
) -> list[Estimate]:
    """Turn pooled event arrays (from :func:`run_episodes`) into :class:`Estimate` rows.

    ``lemma1proof`` is reported in mode paper only (in mode sound it is Lemma 1 itself);
    ``pcbf`` only for the step program (``controller`` "program…" or "privacy…"), the one
    controller that targets b(z') ≥ α b(z) with the scenario's α.
    """
    d1, d2 = sc.privacy.delta1, sc.privacy.delta2
    df = 1.0 - (1.0 - d1) * (1.0 - d2)
    H = int(events["H_steps"][0]) if events["H_steps"].size else 0
    bounds = {
        "lemma1": 1 - d1,
        "lemma1proof": 1 - d1,
        "lemma2": 1 - d2,
        "step": 1 - df,
        "pcbf": 1 - df,
        "thm2": 1 - df,
        "horizon": (1 - df) ** H,
    }
    program = controller.startswith(("program", "privacy"))
    out = []
    for m in modes:
        for e in ("lemma1", "lemma1proof", "lemma2", "step", "pcbf", "thm2", "horizon"):
            if e == "lemma1proof" and m != "paper":
                continue
            if e == "pcbf" and not program:
                continue
            key = f"{e}_{m}"
            if key not in events:
                continue
            a = np.asarray(events[key], dtype=bool)
            out.append(
                Estimate(
                    name=e,
                    mode=m,
                    controller=controller,
                    claim=_CLAIMS[e],
                    successes=int(a.sum()),
                    trials=int(a.size),
                    bound=float(bounds[e]),
                    confidence=confidence,
                    note=note,
                )
            )
    return out


def context_from_events(events: dict[str, np.ndarray], modes: Sequence[str] = MODES) -> dict:
    """Medians of b(z_k), Δ_b and Δ_r (resampling steps) per mode, and uncertified steps: the
    scale against which the certificates' size can be judged (Theorem 2 needs β > Δ_tot)."""
    out = {}
    for m in modes:
        med = lambda k: float(np.median(events[k])) if events.get(k, np.zeros(0)).size else None  # noqa: E731
        out[m] = {
            "b_median": med(f"b_{m}"),
            "Delta_b_median": med(f"Delta_b_{m}"),
            "Delta_r_median": med(f"Delta_r_{m}"),
            "uncertified_steps": int(np.sum(events.get(f"uncertified_{m}", 0))),
        }
    return out


@dataclass
class MCResult:
    """Monte-Carlo estimates of one or more configurations."""

    estimates: list[Estimate]
    config: dict[str, Any] = field(default_factory=dict)

    def rows(self) -> list[dict[str, Any]]:
        return [e.row() for e in self.estimates]

    def to_csv(self, path: str | Path) -> None:
        import csv

        rows = self.rows()
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            for r in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})

    def to_markdown(self) -> str:
        head = (
            "| controller | mode | claim | draws | p̂ | 95 % CP (one-sided) | claimed ≥ |"
            " verdict |\n"
            "|---|---|---|---:|---:|---|---:|---|\n"
        )
        lines = []
        for e in self.estimates:
            if not e.trials:
                ci = "—"
            elif e.verdict == "fails":
                ci = f"≤ {e.upper:.4f}"
            else:
                ci = f"≥ {e.lower:.4f}"
            p = "—" if not e.trials else f"{e.p_hat:.4f}"
            lines.append(
                f"| {e.controller} | {e.mode} | {e.claim} | {e.trials} | {p} | {ci} |"
                f" {e.bound:.4f} | {e.verdict} |"
            )
        text = head + "\n".join(lines) + "\n"
        ctx = self.config.get("context")
        if ctx:
            text += "\nScale of the certificates (medians over the steps):\n\n"
            for ctl, per in ctx.items():
                for m, c in per.items():
                    f = lambda v: "—" if v is None else f"{v:.3g}"  # noqa: E731
                    text += (
                        f"- {ctl}, {m}: b(z_k) {f(c['b_median'])}, Δ_b {f(c['Delta_b_median'])},"
                        f" Δ_r {f(c['Delta_r_median'])} (resampling steps),"
                        f" uncertified steps {c['uncertified_steps']}\n"
                    )
        return text


def run_mc(
    sc: Scenario | None = None,
    *,
    episodes: int = 2000,
    horizon: float = 1.0,
    controllers: Sequence[str] = ("track", "obfuscate"),
    observer: str | None = "paper",
    mu: float | None = None,
    modes: Sequence[str] = MODES,
    seed: int = 0,
    chunk: int = 50,
    n_jobs: int | None = None,
    out_dir: str | Path | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    backend: str | None = None,
) -> MCResult:
    """Monte-Carlo check of Lemma 1, Lemma 2, the one-step and PCBF conditions, Theorem 2 and
    the horizon statement, for each controller (paper and sound modes; see the module table).

    Parameters
    ----------
    sc : scenario (default: the built-in one with N = 200, N0 = 100 particles).
    episodes : episodes per controller (≥ 2000 for committed results).
    horizon : seconds per episode (H = round(horizon/Δt) steps).
    controllers : closed-loop controllers to check (``"obfuscate"`` uses ``mu`` when given).
    observer : observer preset (``"paper"``, the default: the lemmas' setting, and Lemma 2 needs
        the paper's deterministic copies; ``"robust"``: only Lemma 1 is certified; None: the
        scenario's).
    out_dir : resumable chunk files under ``out_dir/<controller>/``; the estimates are also
        written to ``out_dir/mc.csv`` and ``out_dir/mc.md``.
    scheduler : Dask scheduler address (optional).
    """
    if sc is None:
        sc = Scenario.default().with_(observer={"N": 200, "N0": 100})
    allm = []
    context: dict[str, Any] = {}
    for ctl in controllers:
        sub = None if out_dir is None else Path(out_dir) / (
            ctl if mu is None or ctl != "obfuscate" else f"{ctl}_mu{mu:g}"
        )
        ev = run_episodes(
            sc,
            episodes,
            seed=seed,
            chunk=chunk,
            n_jobs=n_jobs,
            out_dir=sub,
            scheduler=scheduler,
            progress=progress,
            controller=ctl,
            horizon=horizon,
            observer=observer,
            mu=mu if ctl == "obfuscate" else None,
            modes=tuple(modes),
            backend=backend,
        )
        label = ctl if mu is None or ctl != "obfuscate" else f"obfuscate(μ≤{mu:g})"
        allm += estimates_from_events(ev, sc, controller=label, modes=modes)
        context[label] = context_from_events(ev, modes)
    res = MCResult(
        allm,
        config={
            "episodes": episodes,
            "horizon": horizon,
            "steps": int(round(horizon / sc.dt)),
            "controllers": list(controllers),
            "observer": observer,
            "mu": mu,
            "seed": seed,
            "N": sc.observer.N,
            "context": context,
        },
    )
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        res.to_csv(Path(out_dir) / "mc.csv")
        (Path(out_dir) / "mc.md").write_text(res.to_markdown())
        (Path(out_dir) / "mc.json").write_text(json.dumps(res.config, indent=1, default=str))
    return res
