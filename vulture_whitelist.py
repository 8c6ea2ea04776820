"""Names vulture reports as unused that are used, each with why.

Run: ``vulture pcbfopt solvers benchmarks vulture_whitelist.py --min-confidence 60``. This file
is read by vulture, never imported; a name listed here counts as used wherever it is defined.
"""
# ruff: noqa: B018, F821

# the module protocol (PEP 562): lazy names of pcbfopt and pcbfopt.solvers
__getattr__
__dir__

# numba: @overload / @intrinsic implementations are registered by the decorator and called
# from compiled code through the overloaded name (pcbfopt._compiled)
_side_max_ov
_no_side_ov
_kinit_ov
_kext_ov
_as_tup_ov
_wstore_ov
_wbuf_ov
_gloop_ov
_vzero_ov
_scale_div_nb
_ld_mat
_st_mat
_st_vec
_madd
_msub
_mscale
_add_eye
_sym
_vadd
_vaxpy
_dot
_sq_norm
_mm
_quad
_det
_inv
_sym_norm
_soa3
_kalman_cov_post
_kalman_cov_post_diag
__qualname__  # tiny.py: the Python stub of a numba-only helper names itself in its error
typingctx  # vmath.py: an @intrinsic's signature is (typingctx, *args), fixed by numba
signature  # vmath.py: the codegen callback's signature is (context, builder, signature, args)
error_model  # JitOptions (pcbfopt._compiled): keys of a TypedDict, passed as **options to njit
fastmath
# not a false positive: cloud.py's _vsum is unused; it is left to the compiled-pass rework of
# pcbfopt/_compiled, which owns that file
_vsum

# public API, used by callers and the tests rather than inside the package
load_npz  # FeasibilityMap.load_npz, the reader of save_npz
column  # SimulationResult.column, a public accessor of its log
contains  # IntentDomain.contains
violation  # SOC.violation
from_qp  # Program.from_qp
to_qpsolvers  # Program.to_qpsolvers
solve_ipopt  # the "casadi:ipopt" backend, named by string in the registry's table

# fields of results and settings, read by users, the JSON writers (asdict / to_dict) or the tests
wall_s  # SimulationResult.wall_s (its wall time)
prediction  # StepResult.prediction
verify_draws  # [privacy] verify_draws, read by name (getattr) by the sampled mode
n_support  # CloudStats.n_support (a NamedTuple field)
failures  # Verification.failures
H_lower  # Certificates: the JSON fields of `pcbfopt step --json`
log_S_x
log_S_r
log_S_t
log_S_joint
chebyshev_radius
N_eff_sharp
Delta_r_term
duals_recovered  # Solution's typed fields, written by the layers that complete it
program_build_s
fast_path
package  # BackendInfo.package
rebuilds  # ClarabelSession: counters the tests read
updates

# attributes set on foreign objects, read by those libraries
verbose  # clarabel.DefaultSettings
tol_feas
tol_gap_abs
tol_gap_rel
has_canonical_format  # scipy.sparse's flags on the light CSC matrix handed to backends
has_sorted_indices

# fields of typed results read by their to_dict()/asdict() (the JSON a run writes) and by the
# CLI's tables, not by attribute in the package
_.must_trigger  # ResamplingBound (pcbf.jitter_point): printed by certify --json
_.mean_part
_.reflection_part
_.fresh_part
_.problems  # SetSummary (bench.problems): written to run.json
_.formats
_.sgm_primal  # SolverTotals (bench.report): the report's table and summary.json
_.sgm_dual
_.sgm_gap
_.warm_start_how  # solvers.info(): `pcbfopt backends`
# public methods for users and tests (not called inside the package)
_.figure  # FeasibilityMap.figure: the Figure of .plot, for inspection
