"""Mutation check of the certificate chain: every named mutant must be killed by the tests.

Not a test module (pytest collects ``test_*.py`` only); run it from the project root::

    python tests/mutation_check.py              # all mutants, numpy paths (PCBFOPT_NO_NUMBA=1)
    python tests/mutation_check.py --list       # the mutants and the tests that must kill them
    python tests/mutation_check.py -k kappa     # the mutants whose name contains "kappa"
    python tests/mutation_check.py --numba      # with the compiled kernels (compiled first),
                                                # and the mutants of compiled passes

How it works: the packages of ``[tool.setuptools] package-dir`` in pyproject.toml, ``tests/``
and ``pyproject.toml`` are copied to a temporary directory (the working tree is never touched:
others edit it at the same time). Each mutant is a textual patch — one exact ``old`` string,
which must occur exactly once in the package sources, replaced by ``new`` — applied to the copy
alone; its tests run there with ``python -m pytest -x -q`` on ``PYTHONPATH=<copy>`` (checked:
``pcbfopt`` and ``pcbfopt.solvers`` must import from the copy), then the file is restored. A
mutant is *killed* when pytest fails. Before the mutants, the unmutated copy must pass every
selected test (else the check is meaningless and stops).

Mutants are located by their text, not their module path, so they survive moves of code
between modules; a mutant whose ``old`` text is gone (or ambiguous) is reported as STALE and
fails the check — update its text (and ``file``, the hint shown in the report) when the code
it mutates changes. Exit status: 0 when every mutant was killed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHAIN = ["tests/test_certificate_chain.py"]
DELTA_R = ["tests/test_certificates.py::test_Delta_r_matches_loop"]
JIT = "tests/test_jitter.py"
STEP_LEAST_MU = "tests/test_step.py::test_interpolation_family_least_mu_on_a_feasible_step"
COVER = "tests/test_cover_radius.py"


@dataclass(frozen=True)
class Mutant:
    name: str
    file: str  # where the text is today (a hint: the text is searched in every source file)
    old: str
    new: str
    tests: list[str] = field(default_factory=lambda: list(CHAIN))
    why: str = ""
    compiled: bool = False  # a mutant of a compiled pass: checked with --numba only


MUTANTS = [
    Mutant("e_without_kappa", "pcbfopt/pcbf/lemma1.py",
           "    return dbar * dt + kappa\n", "    return dbar * dt + 0.0 * kappa\n",
           why="e = d̄Δt + κ_n loses κ_n (2.09 → 0.01 on the default scenario)"),
    Mutant("kappa_smallest_eigenvalue", "pcbfopt/pcbf/lemma1.py",
           "np.frombuffer(data).reshape(shape))[-1])", "np.frombuffer(data).reshape(shape))[0])",
           why="‖Δ‖ taken as the smallest eigenvalue (equal only for Δ ∝ I)"),
    Mutant("kappa_log_term", "pcbfopt/pcbf/lemma1.py",
           "2.0 * math.sqrt(n * L) + 2.0 * L)", "2.0 * math.sqrt(n * L) + L)",
           why="Laurent–Massart's −2 log δ1 halved"),
    Mutant("c_B_paper_3_to_1", "pcbfopt/pcbf/lemma1.py",
           'return 3 if (mode == "paper" or kind == "paper") else 1',
           'return 1 if (mode == "paper" or kind == "paper") else 1',
           why="c_B = 1 in mode paper (three log-ratios printed)"),
    Mutant("c_B_sound_1_to_3", "pcbfopt/pcbf/lemma1.py",
           'return 3 if (mode == "paper" or kind == "paper") else 1',
           'return 3 if (mode == "paper" or kind == "paper") else 3',
           why="c_B = 3 in mode sound (one log-ratio per term is due)"),
    Mutant("dM_sign_in_k", "pcbfopt/pcbf/step.py",
           "G = Increment(m * D + dM * rho_c, dM)", "G = Increment(m * D - dM * rho_c, dM)",
           why="k = m D − dM ρ_c"),
    Mutant("dM_drops_factor_2", "pcbfopt/pcbf/lemma1.py",
           "dM = 2.0 * float(spectral_norms(M - M[0]).max())",
           "dM = 1.0 * float(spectral_norms(M - M[0]).max())",
           tests=["tests/test_certificates.py::test_curvature_bounds_loop"] + CHAIN,
           why="dM = max ‖M_j − M_1‖ without the 2 (numpy path of curvature_bounds)"),
    Mutant("psi_without_abs", "pcbfopt/pcbf/step.py",
           "ps = max(abs(st.log_r_max), abs(st.log_r_min))",
           "ps = max(st.log_r_max, st.log_r_min)",
           why="ψ = max log r_j, ignoring |log min_j r_j|"),
    Mutant("hoeffding_sound_N0_not_squared", "pcbfopt/pcbf/lemma2.py",
           "math.log(terms / delta2) / (2.0 * N0 * N0))",
           "math.log(terms / delta2) / (2.0 * N0))",
           tests=DELTA_R + CHAIN, why="sound ε = sqrt(N' log(1/δ2)/(2 N0))"),
    Mutant("hoeffding_paper_3_to_1", "pcbfopt/pcbf/lemma2.py",
           "math.sqrt(math.log(3.0 / delta2) / (2.0 * N0))",
           "math.sqrt(math.log(1.0 / delta2) / (2.0 * N0))",
           tests=DELTA_R + CHAIN, why="printed ε without the split of δ2 over three terms"),
    Mutant("Delta_r_N_to_N0", "pcbfopt/pcbf/lemma2.py",
           "return _log_add(log_A_f, N_prime * E_f + tail) - math.log(N) - log_S_f",
           "return _log_add(log_A_f, N_prime * E_f + tail) - math.log(N0) - log_S_f",
           tests=DELTA_R + CHAIN, why="Δ_r's denominator N S_f(z♯) with N0 for N"),
    Mutant("Delta_r_fresh_N0_for_N_prime", "pcbfopt/pcbf/lemma2.py",
           "return _log_add(log_A_f, N_prime * E_f + tail) - math.log(N) - log_S_f",
           "return _log_add(log_A_f, N0 * E_f + tail) - math.log(N) - log_S_f",
           tests=DELTA_R + CHAIN, why="E_π[Ȳ] = (N'/N0) E_π[f] with N0 fresh slots for N'"),
    Mutant("paper_B1_plus_e", "pcbfopt/pcbf/lemma1.py",
           "return cB * (psi + G.k * e), cB * G.k * Dq",
           "return cB * (psi + G.k * e), cB * G.k * (Dq + e)",
           why="printed B1 = c_B L (D_q + e)"),
    Mutant("sound_Delta_b_mu_for_1_minus_mu", "pcbfopt/pcbf/lemma1.py",
           "return cB * (psi + G((1.0 - mu) * Dq + e))",
           "return cB * (psi + G(mu * Dq + e))",
           why="‖p − ȳ‖ = μ D_q at u_b(μ) instead of (1 − μ) D_q"),
    Mutant("privacy_radius_keeps_e", "pcbfopt/pcbf/theorem2.py",
           "        return None\n    return g - e\n", "        return None\n    return g\n",
           tests=CHAIN + [STEP_LEAST_MU],
           why="ρ_priv = G⁻¹(·) without − e"),
    Mutant("g_inverse_half", "pcbfopt/pcbf/lemma1.py",
           "return 2.0 * v / (math.sqrt(k * k + 2.0 * dM * v) + k)",
           "return v / (math.sqrt(k * k + 2.0 * dM * v) + k)",
           why="g⁻¹ off by a factor 2"),
    Mutant("L_paper_largest_eigenvalue", "pcbfopt/pcbf/lemma1.py",
           "np.linalg.eigvalsh(np.asarray(Delta, dtype=np.float64))[0]",
           "np.linalg.eigvalsh(np.asarray(Delta, dtype=np.float64))[-1]",
           why="‖Δ⁻¹‖ = 1/λ_max(Δ) instead of 1/λ_min(Δ)"),
    Mutant("resample_at_N_eff_equal_N0_skipped", "pcbfopt/observer/filter.py",
           "    if effective_sample_size(w) > ob.N0:\n        return zs\n",
           "    if effective_sample_size(w) >= ob.N0:\n        return zs\n",
           tests=["tests/test_observer.py::test_no_resampling_when_neff_exceeds_N0_and_resampling_at_N0"],
           why="resampling triggered only when N_eff < N0 (method.md §2.5: N_eff ≤ N0)"),
    # the jittered resampling bound (pcbf.jitter_point, jitter_ball): each caught by a test
    Mutant("jitter_drops_variance_term", "pcbfopt/pcbf/jitter_point.py",
           "    tt = np.minimum(deviation_t(V, ell), M * math.expm1(ell))\n",
           "    tt = np.minimum(deviation_t(0.0 * V, ell), M * math.expm1(ell))\n",
           tests=[JIT + "::test_assembly_written_out"],
           why="the deviation without the copies' and fresh draws' variance"),
    Mutant("jitter_drops_reflection_term", "pcbfopt/pcbf/jitter_point.py",
           "    fx1 = np.exp(block_log_moment(Dx, pout, sx, ob.sigma_x, n, 1.0))\n",
           "    fx1 = np.exp(block_log_moment(Dx, 0.0 * pout, sx, ob.sigma_x, n, 1.0))\n",
           tests=[JIT + "::test_kernel_bounds_against_monte_carlo"],
           why="f̃_x = G_x without P[out]: E f(v) alone is too small near the edge of Θ"),
    Mutant("jitter_drops_fresh_part", "pcbfopt/pcbf/jitter_point.py",
           "        fresh = parts.nf_hi * E_pi_gamma(nu, sc)\n",
           "        fresh = 0.0 * parts.nf_hi * E_pi_gamma(nu, sc)\n",
           tests=[JIT + "::test_assembly_written_out"],
           why="the fresh particles' mean N_f E_π f left out"),
    Mutant("jitter_f2_width_halved", "pcbfopt/pcbf/jitter_point.py",
           "    fx2 = np.exp(block_log_moment(Dx, pout, sx, ob.sigma_x, n, 2.0))\n",
           "    fx2 = np.exp(block_log_moment(Dx, pout, sx, ob.sigma_x, n, 4.0))\n",
           tests=[JIT + "::test_variance_is_halved_not_the_width"],
           why="f² as the kernel with s → s/2 (width halved) instead of s/√2 (variance halved)"),
    Mutant("jitter_f2_width_halved_r", "pcbfopt/pcbf/jitter_point.py",
           "    fr2 = folded_kernel_mean(r, d.r_min, d.r_max, sr, rs / math.sqrt(2.0), th.r)\n",
           "    fr2 = folded_kernel_mean(r, d.r_min, d.r_max, sr, rs / 2.0, th.r)\n",
           tests=[JIT + "::test_kernel_bounds_against_monte_carlo"],
           why="the r row's f² with s/2"),
    Mutant("jitter_trigger_at_cell_centre", "pcbfopt/pcbf/jitter_ball.py",
           "        return parts, neff_lo <= N0, neff_hi <= N0\n",
           "        yc = 0.5 * (lo + hi)  # a cell of one point: its centre\n"
           "        w0 = _cell_weights_numpy(wc, yc, yc, R)[0]\n"
           "        c0 = np.floor((1.0 + 1e-9) / (w0 * w0).sum(axis=1)) <= N0\n"
           "        return parts, c0, c0\n",
           tests=[JIT + "::test_trigger_decided_on_the_cells_not_at_the_centre"],
           why="the trigger decided at the cell's centre, not from the weight brackets"),
    Mutant("jitter_bernstein_range_term", "pcbfopt/pcbf/jitter_point.py",
           "    out = ell / 3.0 + np.sqrt(ell * ell / 9.0 + 2.0 * np.maximum(V, 0.0) * ell)\n",
           "    out = np.sqrt(2.0 * np.maximum(V, 0.0) * ell)\n",
           tests=[JIT + "::test_bernstein_t_solves_its_equation"],
           why="Bernstein's t without its range term ℓ/3"),
    # Lemma 2's drop over cells, systematic scheme: the numpy reference (caught by the validity
    # test on the numpy paths, by the agreement test with --numba) and the compiled pass
    Mutant("drop_cells_caps_without_their_unit", "pcbfopt/pcbf/certify.py",
           "    caps = np.minimum(np.floor(Mk * whi + tau) + 1.0, float(Mk))\n",
           "    caps = np.minimum(np.floor(Mk * whi + tau), float(Mk))\n",
           tests=["tests/test_paired.py::test_paired_bound_below_every_point",
                  "tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="a copy count capped at ⌊M w♯_j + τ⌋ (systematic counts reach it + 1)"),
    Mutant("bennett_compiled_lower_end", "pcbfopt/_compiled/cells.py",
           "    return min(hi * (1.0 + 1e-12), bern)\n", "    return min(lo, bern)\n",
           tests=["tests/test_jitter.py::test_compiled_count_parts_agree_with_numpy"],
           why="the compiled Bennett bisection returns the lower end (where V h(t/V) < ℓ)",
           compiled=True),
    Mutant("drop_cells_compiled_caps_without_their_unit", "pcbfopt/_compiled/cells.py",
           "        cj = min(np.floor(Mk * wh[j] + tau) + 1.0, Mk)\n",
           "        cj = min(np.floor(Mk * wh[j] + tau), Mk)\n",
           tests=["tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="the compiled pass's caps without their unit", compiled=True),
    Mutant("greedy_compiled_overfills", "pcbfopt/_compiled/cells.py",
           "        take = min(extra[j], rem)\n", "        take = extra[j]\n",
           tests=["tests/test_jitter.py::test_compiled_count_parts_agree_with_numpy"],
           why="the compiled greedy count maximum takes a particle's extra units past the "
               "units left", compiled=True),
    Mutant("centre_brackets_curvature_halved", "pcbfopt/_compiled/certify.py",
           "        tp[j] = L[j] + (a + b) + 0.5 * dneg[j] * r2k\n",
           "        tp[j] = L[j] + (a + b) + 0.25 * dneg[j] * r2k\n",
           tests=["tests/test_certify.py::test_numba_sums_equal_numpy_reference",
                  "tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="the cells' upper bracket with half its curvature term (shared by the sums "
               "and the drop's weight brackets)", compiled=True),
    Mutant("cell_sums_fastmath_nsz", "pcbfopt/_compiled/certify.py",
           "inlined: LLVM then folds its rounding step away, :mod:`pcbfopt._compiled.vmath`).\n"
           "_FM = {\"reassoc\", \"contract\"}\n",
           "inlined: LLVM then folds its rounding step away, :mod:`pcbfopt._compiled.vmath`).\n"
           "_FM = {\"reassoc\", \"contract\", \"nsz\"}\n",
           tests=["tests/test_certify.py::test_numba_sums_equal_numpy_reference"],
           why="the sums' kernel allowed nsz with vexp inlined (its exponentials then wrong)",
           compiled=True),
    Mutant("paper_drop_compiled_without_the_constant_eps", "pcbfopt/_compiled/cells.py",
           "        rest = Np * E + (h if comb_paper else math.sqrt(Np * kap))\n",
           "        rest = Np * E + (0.0 if comb_paper else math.sqrt(Np * kap))\n",
           tests=["tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="the compiled paper-scheme drop without the paper's ε in the rest",
           compiled=True),
    Mutant("paper_drop_compiled_floors_from_the_upper_weights", "pcbfopt/_compiled/cells.py",
           "                floors[j] = np.floor((1.0 - 1e-9) * Nfull * wl[j] / weff_hi)\n",
           "                floors[j] = np.floor((1.0 - 1e-9) * Nfull * wh[j] / weff_hi)\n",
           tests=["tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="the compiled paper-scheme floors from w_hi (a copy count it may not reach)",
           compiled=True),
    Mutant("paper_drop_compiled_linear_max_without_the_rest", "pcbfopt/_compiled/cells.py",
           "            best = max(best, a * ef + rest)\n",
           "            best = max(best, a * ef)\n",
           tests=["tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="the paper-scheme drop's linear-space maximum without the rest (N − C)E + ε",
           compiled=True),
    Mutant("paper_drop_compiled_order_statistic_off_by_one", "pcbfopt/_compiled/cells.py",
           "    return s, p[N - k]\n", "    return s, p[min(N - k + 1, N - 1)]\n",
           tests=["tests/test_paired.py::test_compiled_drop_pass_agrees_with_numpy"],
           why="the k-th largest weight bracket taken one place off", compiled=True),
    # the tight search's stopping rules (pcbf/tight.py)
    Mutant("tight_undecided_end_at_full_tol", "pcbfopt/pcbf/tight.py",
           "    while min(hi, unres) - lo > (gap_undecided if unres <= hi else tol):\n",
           "    while min(hi, unres) - lo > tol:\n",
           tests=["tests/test_tight.py::"
                  "test_an_undecided_end_stops_the_bisection_coarser_and_the_radius_stays_valid"],
           why="the bisection narrows an undecided end to tol (a search that ends undecided "
               "per halving)"),
    Mutant("tight_refuted_end_at_the_coarse_gap", "pcbfopt/pcbf/tight.py",
           "    while min(hi, unres) - lo > (gap_undecided if unres <= hi else tol):\n",
           "    while min(hi, unres) - lo > gap_undecided:\n",
           tests=["tests/test_tight.py::test_ball_is_certified_and_tight"],
           why="a refuted end left 1/32 of the range away instead of within tol"),
    Mutant("tight_rho_max_without_second_try", "pcbfopt/pcbf/tight.py",
           "            if 0 < rho < rho_max and level - pb.value > pb.upper - level:\n",
           "            if rho > 0 and level - pb.value > pb.upper - level:\n",
           tests=["tests/test_tight.py::test_rho_max_gets_the_second_try"],
           why="rho_max's paired search stops after its first try"),
    # the cover search of the tight radius (pcbf/cover_radius.py, pcbf/tight.py)
    Mutant("cover_distance_to_the_far_corner", "pcbfopt/pcbf/cover_radius.py",
           "    near = np.clip(0.0, lo, hi)\n    return np.sqrt(",
           "    near = np.maximum(np.abs(lo), np.abs(hi))\n    return np.sqrt(",
           tests=[COVER + "::test_radius_of_a_ball_shaped_level_set"],
           why="a cell's distance from c taken to its far corner: the radius reaches into "
               "cells below the level"),
    Mutant("cover_above_read_as_a_refutation", "pcbfopt/pcbf/cover_radius.py",
           '                if verdict == "below":\n                    r_hi, witness, learnt',
           '                if verdict != "undecided":\n                    r_hi, witness, learnt',
           tests=[COVER + "::test_radius_of_a_ball_shaped_level_set"],
           why="a point whose value is above the level taken as refuting the radii past it"),
    Mutant("cover_jitter_cells_without_the_jittered_bound", "pcbfopt/pcbf/tight.py",
           '            return {"value": np.minimum(lb, J), "lb": lb,',
           '            return {"value": lb + 0.0 * J, "lb": lb,',
           tests=[COVER + "::test_cover_radius_against_the_robust_observer"],
           why="the robust observer's cells valued by b♯ alone, as if nothing resampled"),
    Mutant("cover_certificate_lower_from_its_sampled_value", "pcbfopt/pcbf/sharp_cells.py",
           "        L = min(float(lb[low[0]]), upper)\n", "        L = upper\n",
           tests=[COVER + "::test_cover_radius_is_certified_and_agrees_with_the_bisection"],
           why="the cover's certificate claiming its least sampled b♯ as the lower bound"),
    Mutant("cover_paired_cells_without_the_drop", "pcbfopt/pcbf/drop_ball.py",
           "            vs.append(lb - D)\n", "            vs.append(lb - 0.0 * D)\n",
           tests=["tests/test_paired.py", COVER],
           why="the paired cells' value without Lemma 2's drop"),
    Mutant("cover_tol_zero_ignored", "pcbfopt/pcbf/cover_radius.py",
           "        t_here = tol if r_c >= e or tol_zero is None else tol_zero\n",
           "        t_here = tol\n",
           tests=[COVER + "::test_a_coarse_tolerance_still_finds_a_small_radius_with_tol_zero"],
           why="the coarse tolerance used near B(c, e) too: a small radius left undecided"),
    # the sampled check's bounded draws (pcbf/sampled.py, pcbf/jitter_point.py)
    Mutant("bounded_draws_without_the_deviation", "pcbfopt/pcbf/jitter_point.py",
           "    return tt, -np.log(np.minimum((M + tt) / N, 1.0))",
           "    tt = 0.0 * M\n    return tt, -np.log(np.minimum((M + tt) / N, 1.0))",
           tests=["tests/test_sampled.py::test_bounded_value_holds_with_its_probability_against"
                  "_the_observer"],
           why="a bounded draw valued by its counts' mean alone: about its median, not a bound"),
    Mutant("bounded_check_keeps_its_tail", "pcbfopt/pcbf/sampled.py",
           "clopper_pearson_lower(c, M, conf) - draws.tail)",
           "clopper_pearson_lower(c, M, conf) - 0.0 * draws.tail)",
           tests=["tests/test_sampled.py::test_bounded_check_takes_the_tail_off_p_lo"],
           why="a check with bounded draws claiming Clopper-Pearson's p_lo whole"),
    # the copies' tails (pcbf/jitter_tail.py; the leaving draws' part in jitter_point)
    Mutant("tail_without_union_term", "pcbfopt/pcbf/jitter_tail.py",
           "    return largest_level(Tsum, eta1)",
           "    return largest_level(Tsum, np.inf)",
           tests=["tests/test_jitter_tail.py::test_tail_levels_is_the_largest_qualifying_level_by"
                  "_a_direct_loop"],
           why="truncating at any τ as if no copy could exceed it (the union term P[max > τ])"),
    Mutant("tail_leaving_draws_worth_nothing", "pcbfopt/pcbf/jitter_point.py",
           "                        _log_H(D2, coef, cterm))\n",
           "                        _log_H(D2, coef, cterm)) * 0.0 - np.inf\n",
           tests=["tests/test_jitter_tail.py::test_block_moments_bound_monte_carlo"],
           why="the draws that leave Θ (mapped back toward θ*) left out of a block's moments"),
    Mutant("tail_H_without_its_chi2_factor", "pcbfopt/pcbf/jitter_point.py",
           "    return np.min(coef[:, :, None] * D2[None, None, :] + cterm[:, :, None], axis=1)",
           "    return np.min(coef[:, :, None] * D2[None, None, :] + 0.0 * cterm, axis=1)",
           tests=["tests/test_jitter_tail.py::test_out_moment_bounds_the_integral_over_the"
                  "_jitter_length"],
           why="H_k without E e^{cρ²} = (1 − 2c)^{−n/2}: the leaving draws' jitter length"),
    Mutant("box_tails_without_the_extra_copies", "pcbfopt/pcbf/jitter_point.py",
           '    Tsum = np.einsum("kj,cgj->ckg", floors + extra, tab)',
           '    Tsum = np.einsum("kj,cgj->ckg", floors + 0.0 * extra, tab)',
           tests=["tests/test_jitter_tail.py::test_box_tail_levels_cover_every_count_vector_of"
                  "_the_box"],
           why="a cell's tail term at its floors only: counts the box allows left out"),
    Mutant("tail_markov_power_inverted", "pcbfopt/pcbf/jitter_tail.py",
           "        out = np.minimum(out, logm[i][None, :] + k * g)\n",
           "        out = np.minimum(out, logm[i][None, :] - k * g)\n",
           tests=["tests/test_jitter_tail.py::test_tail_table_bounds_the_frequency_of_large"
                  "_kernels"],
           why="Markov on the k-th power with τ^k instead of τ^{−k}"),
]


# ----------------------------------------------------------------------------- the copy
def package_dirs() -> dict[str, str]:
    """{source dir relative to ROOT: destination dir relative to the copy}, from pyproject."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = cfg.get("package-dir") or {p: p.replace(".", "/") for p in cfg["packages"]}
    return {src: pkg.replace(".", "/") for pkg, src in mapping.items()}


def make_copy(dest: Path) -> dict[str, Path]:
    """Copy the packages, tests/ and pyproject.toml; return {source file: its copy}."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    files: dict[str, Path] = {}
    # parents first, so that a sub-package's copy (pcbfopt/solvers) lands inside its parent's
    for src, dst in sorted(package_dirs().items(), key=lambda kv: kv[1].count("/")):
        shutil.copytree(ROOT / src, dest / dst, ignore=ignore, dirs_exist_ok=True)
        for f in (ROOT / src).rglob("*.py"):
            if "__pycache__" not in f.parts:
                files[str(f.relative_to(ROOT))] = dest / dst / f.relative_to(ROOT / src)
    shutil.copytree(ROOT / "tests", dest / "tests", ignore=ignore)
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return files


def environment(copy: Path, numba: bool) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(copy) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("PCBFOPT_EXPLORE", None)
    if numba:
        env.pop("PCBFOPT_NO_NUMBA", None)
        env["NUMBA_CACHE_DIR"] = str(copy / ".numba_cache")
    else:
        env["PCBFOPT_NO_NUMBA"] = "1"
    return env


def check_imports_from(copy: Path, env: dict[str, str]) -> None:
    code = ("import pcbfopt, pcbfopt.solvers; "
            "print(pcbfopt.__file__); print(pcbfopt.solvers.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=copy, env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    for path in out:
        if not Path(path).resolve().is_relative_to(copy.resolve()):
            sys.exit(f"mutation_check: {path} is imported, not the copy in {copy}: "
                     "the mutants would not be seen (check PYTHONPATH / the editable install)")


def run_tests(copy: Path, env: dict[str, str], tests: list[str]) -> tuple[bool, str, float]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                        *tests], cwd=copy, env=env, capture_output=True, text=True)
    tail = (r.stdout.strip().splitlines() or [""])[-1]
    return r.returncode == 0, tail, time.perf_counter() - t0


def locate(m: Mutant, files: dict[str, Path]) -> tuple[str, Path] | str:
    """The one source file holding m.old exactly once, or why not (STALE)."""
    hits = [(rel, p) for rel, p in files.items() if p.read_text().count(m.old) > 0]
    if len(hits) == 1 and hits[0][1].read_text().count(m.old) == 1:
        return hits[0]
    where = ", ".join(rel for rel, _ in hits) or "no source file"
    count = sum(p.read_text().count(m.old) for _, p in hits)
    return f"STALE: the text occurs in {where} ({count} times, once is needed)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-k", default="", help="only the mutants whose name contains this")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--numba", action="store_true", help="run with the compiled kernels")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if args.k in m.name and (args.numba or not m.compiled)]
    if args.list:
        for m in chosen:
            print(f"{m.name:38s} {m.file}: {m.why}\n{'':38s} tests: {' '.join(m.tests)}")
        return 0
    if not chosen:
        print(f"no mutant matches -k {args.k!r}")
        return 1
    with tempfile.TemporaryDirectory(prefix="pcbfopt-mutants-") as tmp:
        copy = Path(tmp)
        files = make_copy(copy)
        env = environment(copy, args.numba)
        check_imports_from(copy, env)
        selected = sorted({t for m in chosen for t in m.tests})
        ok, tail, sec = run_tests(copy, env, selected)
        print(f"baseline (unmutated copy): {'pass' if ok else 'FAIL'} in {sec:.1f} s — {tail}")
        if not ok:
            print("the unmutated copy must pass the selected tests: fix them first")
            return 1
        survived = []
        for m in chosen:
            loc = locate(m, files)
            if isinstance(loc, str):
                print(f"{m.name:38s} {loc}")
                survived.append(m.name)
                continue
            rel, path = loc
            text = path.read_text()
            path.write_text(text.replace(m.old, m.new, 1))
            try:
                passed, tail, sec = run_tests(copy, env, m.tests)
            finally:
                path.write_text(text)
            verdict = "SURVIVED" if passed else "killed"
            print(f"{m.name:38s} {verdict:8s} {sec:5.1f} s  {rel}  ({tail})")
            if passed:
                survived.append(m.name)
    print(f"{len(chosen) - len(survived)} of {len(chosen)} mutants killed"
          + (f"; not killed: {', '.join(survived)}" if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
