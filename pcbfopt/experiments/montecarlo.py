"""Monte-Carlo checks of the paper's probability claims in closed loop.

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
| ``horizon`` | b(z_H) ≥ b(z_0) − Σ_k Δ_tot,k, one draw per episode (method.md §4) | ≥ (1 − δ_f)^H |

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
from pcbfopt.experiments.settings import SimulationSettings
from pcbfopt.params import CONTROLLERS, check_choice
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
    "CLAIMED_MODES",
    "EPISODE",
    "MC_EPISODE",
    "CLOSED_LOOP_EPISODE",
    "closed_loop_episode",
    "closed_loop_estimates",
    "run_closed_loop_mc",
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


def _settings(settings: Any, default: SimulationSettings) -> SimulationSettings:
    if settings is None:
        return default
    if not isinstance(settings, SimulationSettings):
        raise ParameterError.of("settings", type(settings).__name__,
                                "None or a SimulationSettings")
    return settings


#: The episodes of :func:`episode_events` unless told: the tracking controller for 1 s.
EPISODE = SimulationSettings(controller="track", horizon=1.0)


def episode_events(
    sc: Scenario,
    seed: int,
    *,
    settings: SimulationSettings | None = None,
    modes: Sequence[str] = MODES,
) -> dict[str, np.ndarray]:
    """Run one closed-loop episode and return its event indicators (see the module table).

    ``settings``: the episode's run (default :data:`EPISODE`: tracking, 1 s; the controller,
    observer, μ, horizon, backend … of :class:`~pcbfopt.experiments.settings.SimulationSettings`)
    but its seed, which is ``seed``, and the exact KL, which is off.

    Returns a dict with, per mode m, ``"<event>_<m>"`` boolean arrays over the steps where the
    event is defined (for ``lemma2`` the resampling steps, for ``thm2`` the steps in C^β with
    β > Δ_tot), and ``"horizon_<m>"`` (one boolean), ``"H_steps"``, and the margins
    ``"lemma1_margin_<m>"`` (b(z♯) − b(z) + Δ_b, ≥ 0 on the event).
    """
    from pcbfopt.experiments.simulate import simulate

    settings = _settings(settings, EPISODE)
    settings.require_unset("an episode", "seed", "exact_kl_every")
    res = simulate(sc, settings.replace(seed=seed, exact_kl_every=0),
                   certify_modes=tuple(modes))
    return _events_from_log(res.log, sc, modes)


def _events_from_log(log: dict[str, np.ndarray], sc: Scenario, modes) -> dict[str, np.ndarray]:
    """Event indicators of one episode's log (rows k = 0 … H; step k is row k → row k+1).

    A step enters an estimate only where its certificates are defined (finite): Lemma 1 where
    Δ_b is, Lemma 2 on resampling steps where Δ_r is (it is undefined for a random resampling
    scheme, method.md §4), the one-step bound where both are; the horizon event only when every step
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
    opts = dict(opts)
    # looked up at call time (a module attribute, so that it can be replaced in tests)
    fn = globals()[_EPISODES[opts.pop("episode", "certificates")]]
    evs = [fn(sc, s, **opts) for s in seeds]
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
    opts : passed to :func:`episode_events` (settings, modes); with ``episode="closed_loop"``
        to :func:`closed_loop_episode` instead (settings, prefix, pool, pool_seed).

    Returns
    -------
    The concatenated event arrays of all episodes.
    """
    for name, v, lo in (("episodes", episodes, 1), ("chunk", chunk, 1)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise ParameterError.of(name, v, f"an integer >= {lo}")
    if opts.get("episode", "certificates") not in _EPISODES:
        raise ParameterError.of("episode", opts["episode"], "one of " + ", ".join(
            map(repr, _EPISODES)))
    if opts.get("settings") is not None:
        _settings(opts["settings"], EPISODE)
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
        confs = {e.confidence for e in self.estimates}
        c = f"{100 * confs.pop():g} %" if len(confs) == 1 else "per-row"
        head = (
            f"| controller | mode | claim | draws | p̂ | {c} CP (one-sided) | claimed ≥ |"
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


#: The episodes of :func:`run_mc` unless told: 1 s against the paper's observer (the lemmas'
#: setting; Lemma 2 needs the paper's deterministic copies).
MC_EPISODE = SimulationSettings(horizon=1.0, observer="paper")


def run_mc(
    sc: Scenario | None = None,
    settings: SimulationSettings | None = None,
    *,
    episodes: int = 2000,
    controllers: Sequence[str] = ("track", "obfuscate"),
    modes: Sequence[str] = MODES,
    seed: int = 0,
    chunk: int = 50,
    n_jobs: int | None = None,
    out_dir: str | Path | None = None,
    scheduler: str | None = None,
    progress: bool = True,
) -> MCResult:
    """Monte-Carlo check of Lemma 1, Lemma 2, the one-step and PCBF conditions, Theorem 2 and
    the horizon statement, for each controller (paper and sound modes; see the module table).

    Parameters
    ----------
    sc : scenario (default: the built-in one with N = 200, N0 = 100 particles).
    settings : the episodes' runs (:class:`~pcbfopt.experiments.settings.SimulationSettings`;
        default :data:`MC_EPISODE`: 1 s against the paper's observer — ``observer="robust"``
        certifies only Lemma 1 — the scenario's otherwise), H = round(horizon/Δt) steps; its
        ``mu`` caps the obfuscating controller only. The controller, the seed and the exact
        KL are run_mc's (None there).
    episodes : episodes per controller (≥ 2000 for committed results).
    controllers : closed-loop controllers to check (``"obfuscate"`` uses ``mu`` when given).
    out_dir : resumable chunk files under ``out_dir/<controller>/``; the estimates are also
        written to ``out_dir/mc.csv`` and ``out_dir/mc.md``.
    scheduler : Dask scheduler address (optional).
    """
    if sc is None:
        sc = Scenario.default().with_(observer={"N": 200, "N0": 100})
    settings = _settings(settings, MC_EPISODE)
    settings.require_unset("run_mc", "controller", "seed", "exact_kl_every")
    mu = settings.mu
    horizon = sc.horizon if settings.horizon is None else settings.horizon
    allm = []
    context: dict[str, Any] = {}
    for ctl in controllers:
        check_choice("controllers", ctl, CONTROLLERS)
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
            settings=settings.replace(controller=ctl, mu=mu if ctl == "obfuscate" else None),
            modes=tuple(modes),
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
            "observer": settings.observer,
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


# =========================================================================== the sampled claim
CLAIMED_MODES = ("sampled", "tight")
"""Privacy modes whose per-step claim :func:`run_closed_loop_mc` checks (method.md §6)."""


#: The episodes of :func:`closed_loop_episode` and :func:`run_closed_loop_mc` unless told:
#: privacy "sampled", 1 s of program against the robust observer.
CLOSED_LOOP_EPISODE = SimulationSettings(privacy="sampled", horizon=1.0, observer="robust")


def _claimed_privacy(sc: Scenario, settings: SimulationSettings) -> str:
    """The privacy mode whose claim an episode checks: the settings', else the scenario's."""
    privacy = sc.privacy.privacy if settings.privacy is None else settings.privacy
    check_choice("privacy", privacy, CLAIMED_MODES)
    return privacy


def _prefix_settings(settings: SimulationSettings, prefix: str) -> SimulationSettings:
    """The run an episode starts on: ``prefix`` against the same observer and disturbance."""
    return SimulationSettings(controller=prefix, observer=settings.observer,
                              disturbance=settings.disturbance, exact_kl_every=0)


def closed_loop_episode(
    sc: Scenario,
    seed: int,
    *,
    settings: SimulationSettings | None = None,
    prefix: str = "track",
    pool: int = 0,
    pool_seed: int = 0,
) -> dict[str, np.ndarray]:
    """One episode of the closed-loop check of a privacy mode's per-step claim (method.md §6).

    ``settings``: the program's run (default :data:`CLOSED_LOOP_EPISODE`; its privacy mode,
    "sampled" or "tight", else the scenario's; its horizon, observer, backend, …); the
    controller ("program"), the seed and the exact KL (off) are the episode's. From
    ``SeedSequence(seed)``: a start step k_s uniform in {0, …, K − H} (K the steps of the
    scenario's horizon t* + 2, H = round(horizon/Δt)), a run of the ``prefix`` controller (a
    seeded tracking run by default) against the same observer (and disturbance) up to
    t = k_s Δt, and from its state (belief z, position x) H steps of the step program with
    that privacy mode against the same observer, with fresh seeds
    (:func:`pcbfopt.experiments.simulate.simulate` with ``start``; k_s = 0 starts from the
    prior). With ``pool`` = P > 0 the prefix is not run
    per episode: the start is step k_s of run p (p uniform in {0 … P−1}) of a fixed pool of P
    seeded ``prefix`` runs over the whole horizon (run p seeded :func:`episode_seed`
    (``pool_seed``, p); built once per process, :func:`_start_pool`). A step *claims* when
    privacy "sampled" verified its u (``verified``) or privacy "tight" certified it
    (``certified``); its event is the
    observed b(z_{k+1}) ≥ level, the level the mode claimed (the log's ``event``).

    Returns
    -------
    dict of arrays: ``first`` (0 or 1 booleans: the event at the episode's first claiming step),
    ``pooled`` (the event at every claiming step), ``unclaimed`` (at the other steps),
    ``p_lo``, ``p_hat`` (claiming steps; NaN for tight), ``slack`` (b(z_{k+1}) − level at the
    claiming steps), ``start_k`` (k_s), ``steps`` (H), ``claimed_steps`` (one integer each).
    """
    from pcbfopt.experiments.simulate import simulate

    settings = _settings(settings, CLOSED_LOOP_EPISODE)
    settings.require_unset("an episode", "controller", "seed", "exact_kl_every")
    privacy = _claimed_privacy(sc, settings)
    horizon = sc.horizon if settings.horizon is None else settings.horizon
    ss = np.random.SeedSequence(int(seed))
    s_start, s_prefix, s_run = ss.spawn(3)
    H = int(round(float(horizon) / sc.dt))
    if H < 1:
        raise ParameterError.of("horizon", horizon, f"at least one step dt = {sc.dt}")
    K = int(round(sc.horizon / sc.dt))
    rs = np.random.default_rng(s_start)
    k_s = int(rs.integers(0, max(K - H, 0) + 1))
    seed_of = lambda q: int(q.generate_state(1, np.uint32)[0])  # noqa: E731
    start = None
    base = _prefix_settings(settings, prefix)
    if pool:
        p = int(rs.integers(0, int(pool)))
        z_s, x_s = _start_pool(sc, base, int(pool), int(pool_seed))[p][k_s]
        start = (z_s, x_s, k_s * sc.dt)
    elif k_s > 0:
        pre = simulate(sc, base.replace(seed=seed_of(s_prefix), horizon=k_s * sc.dt),
                       snapshot_times=(k_s * sc.dt,))
        (t_s, z_s), = pre.snapshots
        start = (z_s, pre.vector("x")[k_s].copy(), t_s)
    run = simulate(sc, settings.replace(controller="program", privacy=privacy,
                                        seed=seed_of(s_run), horizon=H * sc.dt,
                                        exact_kl_every=0), start=start)
    log = run.log
    name = "verified" if privacy == "sampled" else "certified"
    c = log[name][:-1] > 0.5
    ev = log["event"][:-1] > 0.5
    level = log["level"][:-1]
    b_next = log["b"][1:]
    first = ev[c][:1]
    return {
        "first": first,
        "pooled": ev[c],
        "unclaimed": ev[~c],
        "p_lo": log["p_lo"][:-1][c],
        "p_hat": log["p_hat"][:-1][c],
        "slack": (b_next - level)[c],
        "start_k": np.array([k_s]),
        "steps": np.array([H]),
        "claimed_steps": np.array([int(c.sum())]),
    }


_POOLS: dict[tuple, list] = {}


def _start_pool(sc: Scenario, base: SimulationSettings, size: int,
                seed: int) -> list[list[tuple]]:
    """The start states of :func:`closed_loop_episode` with ``pool``: for each of ``size``
    seeded runs of ``base`` (the prefix's settings; run p seeded :func:`episode_seed` (seed, p),
    the scenario's horizon) the (belief, position) of every row k. Built once per process and
    configuration."""
    from pcbfopt.experiments.simulate import simulate

    key = (sc.to_toml(), repr(base), size, seed)
    if key not in _POOLS:
        K = int(round(sc.horizon / sc.dt))
        runs = []
        for p in range(size):
            r = simulate(sc, base.replace(seed=episode_seed(seed, p), horizon=K * sc.dt),
                         snapshot_times=[k * sc.dt for k in range(K + 1)])
            X = r.vector("x")
            runs.append([(z, X[int(round(t / sc.dt))].copy()) for t, z in r.snapshots])
        _POOLS.clear()  # one configuration at a time (memory)
        _POOLS[key] = runs
    return _POOLS[key]


_EPISODES = {"certificates": "episode_events", "closed_loop": "closed_loop_episode"}
"""The episode functions of :func:`run_episodes` (``opts["episode"]``) by name."""


def closed_loop_estimates(
    events: dict[str, np.ndarray],
    sc: Scenario,
    *,
    privacy: str = "sampled",
    label: str = "",
    confidence: float | None = None,
) -> list[Estimate]:
    """The estimates of :func:`run_closed_loop_mc` from pooled episode arrays.

    ``first`` (one trial per episode that claimed at least once; exact, see
    :func:`run_closed_loop_mc`), ``pooled`` (every claiming step) and ``unclaimed`` (the
    steps that did not claim; for context, no claim is made there: its bound is reported as
    the same 1 − δ_f and its verdict is informative only). Bound 1 − δ_f, δ_f = 1 − (1 − δ1)
    (1 − δ2); one-sided Clopper–Pearson bounds at ``confidence`` (default the scenario's
    ``privacy.confidence``, the claimed confidence).
    """
    d1, d2 = sc.privacy.delta1, sc.privacy.delta2
    df = 1.0 - (1.0 - d1) * (1.0 - d2)
    conf = float(sc.privacy.confidence if confidence is None else confidence)
    what = "verified" if privacy == "sampled" else "certified"
    claims = {
        "first": f"b(z') ≥ level at the first {what} step of each episode",
        "pooled": f"b(z') ≥ level at every {what} step (pooled)",
        "unclaimed": f"b(z') ≥ level at the steps not {what} (no claim; context)",
    }
    out = []
    for key, text in claims.items():
        a = np.asarray(events.get(key, np.zeros(0)), dtype=bool)
        out.append(Estimate(name=f"{privacy}_{key}", mode=privacy, controller=label or privacy,
                            claim=text, successes=int(a.sum()), trials=int(a.size),
                            bound=1.0 - df, confidence=conf))
    return out


def run_closed_loop_mc(
    sc: Scenario | None = None,
    settings: SimulationSettings | None = None,
    *,
    episodes: int = 2000,
    prefix: str = "track",
    pool: int = 0,
    seed: int = 0,
    chunk: int = 20,
    n_jobs: int | None = None,
    out_dir: str | Path | None = None,
    scheduler: str | None = None,
    progress: bool = True,
) -> MCResult:
    """Check a privacy mode's per-step claim in closed loop (method.md §6).

    The claim of privacy "sampled": with confidence 1 − ε over the check's draws, a verified
    u_k has P[b(z_{k+1}) ≥ level | z_k, u_k] ≥ 1 − δ_f, under the check's law of d (the
    scenario's ``privacy.disturbance``) and against the observer as it runs. Privacy "tight":
    a certified step has that probability ≥ 1 − δ_f (rigorous where Δ_r is certified). Here
    ``episodes`` independent episodes (:func:`closed_loop_episode`: a random start along a
    seeded run of ``prefix``, then ``horizon`` seconds of the step program) are run against
    ``observer`` (default the robust one: systematic resampling + jitter 0.1, method.md §9.3), and
    the observed events b(z_{k+1}) ≥ level on the claiming steps are counted.

    What is pooled, and why the test is valid. Steps within an episode are dependent, so the
    primary estimate (``<privacy>_first``) takes *one* step per episode: the first claiming
    step τ. τ is a stopping time (whether step k claims is decided from z_k and the check's
    own draws, before y_{k+1} is drawn), so given the history up to τ the event at τ has
    probability p(z_τ, u_τ), the very probability the claim is about; the episodes have
    independent seeds, so the first-step events are independent Bernoulli trials with success
    probability q = E[p(z_τ, u_τ)], and the one-sided Clopper–Pearson bound at the claimed
    confidence is exact for q. The claim gives p(z_τ, u_τ) ≥ 1 − δ_f whenever the check at τ
    was right (probability ≥ 1 − ε/R per check), so it predicts q ≥ 1 − δ_f up to the
    checks' own ε: *holds* (lower bound ≥ 1 − δ_f) agrees with the claim, *fails* (upper bound
    < 1 − δ_f) contradicts it. The closed loop's disturbance must be the law the check assumes:
    privacy "sampled" needs ``agent.disturbance`` = ``privacy.disturbance`` = "uniform" (the
    defaults), else a ParameterError. ``<privacy>_pooled`` counts every claiming step:
    more trials, and still conservative in the sense of the coupling argument (each claiming
    step fails with conditional probability ≤ δ_f given the past, so the failures among the
    first m claiming steps are dominated by Bin(m, δ_f) for every fixed m), but the number of
    claiming steps is itself random, so its bound is approximate; ``<privacy>_unclaimed`` is
    the event where the mode made no claim (context only).

    Parameters
    ----------
    sc : scenario (default the built-in one; its particle count N, e.g.
        ``sc.with_(observer={"N": 500, "N0": 250})``).
    settings : the episodes' program runs
        (:class:`~pcbfopt.experiments.settings.SimulationSettings`; default
        :data:`CLOSED_LOOP_EPISODE`): the privacy mode, ``"sampled"`` or ``"tight"``
        (:data:`CLAIMED_MODES`; None: the scenario's), the seconds of program per episode
        (``horizon``), the observer preset, backend, time budget, …; the controller, the seed
        and the exact KL are the check's (None there).
    episodes : number of episodes.
    prefix : the controller of the run the episodes start on.
    pool : 0 (default): a fresh ``prefix`` run per episode; P > 0: the starts are drawn from a
        fixed pool of P seeded runs (:func:`closed_loop_episode`), which saves the prefix's
        cost (most of an episode's when it has one program step). The test stays exact:
        the claim holds pointwise in the state z_k, so given the pool the episodes' first
        claiming steps are still independent trials, each with success probability the
        average of p(z_τ, u_τ) over its random start — ≥ 1 − δ_f under the claim.
    seed, chunk, n_jobs, out_dir, scheduler, progress : as :func:`run_episodes` (resumable
    chunk files under ``out_dir/<privacy>/``; tqdm over the chunks; joblib workers).

    Returns
    -------
    MCResult with :func:`closed_loop_estimates` and ``config`` (episodes, steps, observer,
    prefix, N, n, seed, the fraction of steps claimed, the median p_lo and the least slack).
    """
    sc = Scenario.default() if sc is None else sc
    if not isinstance(sc, Scenario):
        raise ParameterError.of("sc", type(sc).__name__, "a pcbfopt.Scenario or None")
    settings = _settings(settings, CLOSED_LOOP_EPISODE)
    settings.require_unset("run_closed_loop_mc", "controller", "seed", "exact_kl_every")
    privacy = _claimed_privacy(sc, settings)
    horizon = sc.horizon if settings.horizon is None else settings.horizon
    disturbance = sc.agent.disturbance if settings.disturbance is None else settings.disturbance
    if privacy == "sampled" and (disturbance, sc.privacy.disturbance) != ("uniform", "uniform"):
        raise ParameterError.of(
            "disturbance", (disturbance, sc.privacy.disturbance),
            'agent.disturbance = privacy.disturbance = "uniform": the claim holds under the '
            "law the check draws from, and only the uniform law is the same in the closed loop "
            "(its worst case is taken at the nominal position, the check's at each drawn y)")
    sub = None if out_dir is None else Path(out_dir) / privacy
    ev = run_episodes(sc, episodes, seed=seed, chunk=chunk, n_jobs=n_jobs, out_dir=sub,
                      scheduler=scheduler, progress=progress, episode="closed_loop",
                      settings=settings, prefix=prefix, pool=int(pool), pool_seed=int(seed))
    label = f"{privacy} (n = {sc.n}, N = {sc.observer.N})"
    est = closed_loop_estimates(ev, sc, privacy=privacy, label=label)
    steps = int(np.sum(ev["steps"]))
    claimed = int(np.sum(ev["claimed_steps"]))
    config = {
        "check": "closed_loop", "privacy": privacy, "episodes": int(episodes),
        "horizon": float(horizon), "steps": int(round(horizon / sc.dt)),
        "observer": settings.observer,
        "prefix": prefix, "pool": int(pool), "N": int(sc.observer.N), "n": int(sc.n),
        "seed": int(seed),
        "objective": sc.privacy.objective, "alpha": sc.privacy.alpha,
        "confidence": sc.privacy.confidence,
        "time_budget": (sc.solver.time_budget if settings.time_budget is None
                        else settings.time_budget),
        "claimed_fraction": claimed / steps if steps else None,
        "episodes_claiming": int(ev["first"].size),
        "p_lo_median": float(np.median(ev["p_lo"])) if ev["p_lo"].size and np.any(
            np.isfinite(ev["p_lo"])) else None,
        "slack_min": float(np.min(ev["slack"])) if ev["slack"].size else None,
        "slack_q01": float(np.quantile(ev["slack"], 0.01)) if ev["slack"].size else None,
    }
    res = MCResult(est, config=config)
    if out_dir is not None:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        res.to_csv(d / f"closed_loop_{privacy}.csv")
        (d / f"closed_loop_{privacy}.md").write_text(res.to_markdown())
        (d / f"closed_loop_{privacy}.json").write_text(json.dumps(config, indent=1, default=str))
    return res
