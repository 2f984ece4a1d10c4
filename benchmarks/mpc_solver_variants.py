"""The ``fisher-drift`` MPC's solver variants and C code generation, for ``bench_mpc.py --variants``.

The companion flies one solver (:class:`companion.mpc_fisher.FisherDriftMpc`: Ipopt with an L-BFGS Hessian
on an SX graph around the field window's compiled function, ``calc_lam_p = False``, the variant
``ipopt-lbfgs-sx-callback`` below). The others were measured and are kept here, as a subclass of the flown class
(:func:`variant_class`), so that the benchmark can time them against it on the same states.

The field (``field``): ``callback`` is the flown :class:`companion.field_window_function.WindowMoments`;
``gather`` is how it was evaluated until 2026-12-22, the window's coefficients as NLP parameters gathered by
a symbolic index in an MX graph (:func:`gather_window_spline`; here always both slots, where the flown solver
then had a one-slot NLP for a slot of weight 0: the same solutions, at up to twice the field's cost). With the
callback: median 31.7 -> 21.5 ms on the 419 states of a jacksboro flight, the same mean iterations (13.9); the
field went from 0.3 to 0.04 ms of an objective evaluation, and the rest of the NLP became an SX graph (MX
with the callback: 26 ms). Then the scenarios' recursion compiled too (``recursion``): 21.5 -> 14.2 ms, the
objective and its gradient 11.6 -> 3.6 ms per solve.

The entries below without ``field`` predate it and use ``gather``:

Measured with ``benchmarks/bench_mpc.py`` over 475 posteriors of a recorded jacksboro flight,
``N_s = 20``, ``T = 10``, ``N_dr = 50``, one core. Most of a solve is the map's B-spline (200 points per
evaluation) and Ipopt's own L-BFGS algebra, in about equal parts, at ~50 iterations.
``ipopt-lbfgs-mx-extended`` is the solver as it was (``ipopt-lbfgs-mx-wrapped``) with three changes that
leave the solutions alone; the then flown ``ipopt-lbfgs-mx`` has the first two only (bit for bit):

- the B-spline mapped over the scenarios directly, the clamping to the map done on whole rows, instead
  of calling the field's wrapper function once per point (bit-identical when measured; to rounding,
  1e-16, since the seek set's constraints joined the graph; ~0.8x the time);
- ``calc_lam_p = False``: the parameters' multipliers were computed after every solve and never used;
- ``ipopt.limited_memory_aug_solver = "extended"``: the L-BFGS step from one factorisation of the
  augmented system instead of Sherman-Morrison updates (the same step up to rounding; ~0.85x).

Median 64 -> 43 ms, p95 146 -> 95 ms for ``-extended`` (the then flown variant: 50 / 113 ms, docs/results.md).
From the same start, ``u0`` agrees with the old path to ~1e-13 (median) wherever both solve; along a
flight's warm-start chain, rounding differences grow into another local minimum at a quarter to a third
of the states, as they do for any rounding-level change (an SX graph of the same expressions: 25 %); so
the variant flown then was
``ipopt-lbfgs-mx``, the fastest that gives the old path's solutions bit for bit. ``+codegen`` compiles the
NLP's functions to C once and caches the library (bit-identical, another ~0.75x; then the C file carried
the B-spline tables: minutes and ~5.5 GB to compile, per problem, since the drift samples and the target
are constants of the code). An exact Hessian (Ipopt or ``sqpmethod``) cuts the iterations by half but
costs ~10 ms per Hessian and lands in other local minima; ``sqpmethod`` stops early on many of these
problems.

These figures predate the field window (:mod:`companion.field_window`): the field was then a B-spline of
the map baked into the NLP, later a gather from its parameters (``wrapped`` evaluates it point by point
instead of on whole rows, bit-identical), and the generated C code holds no tables.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi
import numpy as np

from dualnav.companion.field_window import SLOT_PARAMETERS
from dualnav.companion.information_field import N_MOMENTS
from dualnav.companion.mpc_fisher import FisherDriftMpc
from dualnav.terrain.terrain_map import CUBIC_BSPLINE_POWER_MATRIX

__all__ = ["SOLVER_VARIANTS", "FLOWN_VARIANT", "variant_class", "compiled_solver", "gather_window_spline",
           "gather_field", "gather_moments"]

log = logging.getLogger(__name__)

#: How the NLP is built and solved, by name (measured by ``benchmarks/bench_mpc.py``):
#:
#: - ``graph``: ``MX``, or ``SX`` (a ``gather`` field window stays a call node: its symbolic index is MX only);
#: - ``field``: ``callback`` (flown) or ``gather`` (the default of the entries without it; module docstring);
#: - ``recursion``: the scenarios' ``"criterion"`` recursion ``compiled`` (flown,
#:   :class:`companion.scenario_criterion_function.ScenarioCriteria`) or an SX function mapped over the scenarios
#:   in the ``graph`` (the default of the entries without it);
#: - ``wrapped``: the field window evaluated once per scenario point (a call node each), as the map's
#:   B-spline was before; otherwise the same spline is evaluated on whole rows, the clamping too
#:   done on whole rows (the same values, bit for bit);
#: - ``solver``: ``ipopt`` (MUMPS: the only linear solver this build has) or ``sqpmethod`` with
#:   ``qpsol`` (``max_iter_ls = 10``, ``convexify_strategy = "eigen-reflect"``);
#: - ``hessian``: ``limited-memory`` (L-BFGS) or ``exact``;
#: - ``options``: further nlpsol options (``calc_lam_p = False``: the parameters' multipliers are never
#:   used, so do not compute them after each solve);
#: - ``warm_multipliers``: also warm-start the constraint multipliers (Ipopt's warm-start point).
_LEAN = {"calc_lam_p": False}
SOLVER_VARIANTS = {
    "ipopt-lbfgs-sx-callback": {"graph": "SX", "field": "callback", "recursion": "compiled", "solver": "ipopt",
                                "hessian": "limited-memory", "options": _LEAN},
    "ipopt-lbfgs-mx-callback": {"graph": "MX", "field": "callback", "solver": "ipopt", "hessian": "limited-memory",
                                "options": _LEAN},
    "ipopt-lbfgs-sx-callback-graph": {"graph": "SX", "field": "callback", "recursion": "graph", "solver": "ipopt",
                                      "hessian": "limited-memory", "options": _LEAN},
    "ipopt-lbfgs-mx-wrapped": {"graph": "MX", "solver": "ipopt", "hessian": "limited-memory", "wrapped": True},
    "ipopt-lbfgs-mx": {"graph": "MX", "solver": "ipopt", "hessian": "limited-memory", "options": _LEAN},
    "ipopt-lbfgs-mx-extended": {"graph": "MX", "solver": "ipopt", "hessian": "limited-memory",
                                "options": {**_LEAN, "ipopt.limited_memory_aug_solver": "extended"}},
    "ipopt-lbfgs-sx": {"graph": "SX", "solver": "ipopt", "hessian": "limited-memory", "options": _LEAN},
    "ipopt-lbfgs-sx-wrapped": {"graph": "SX", "solver": "ipopt", "hessian": "limited-memory", "wrapped": True,
                               "options": _LEAN},
    "ipopt-lbfgs-mx-history20": {"graph": "MX", "solver": "ipopt", "hessian": "limited-memory",
                                 "options": {**_LEAN, "ipopt.limited_memory_max_history": 20}},
    "ipopt-lbfgs-mx-warm": {"graph": "MX", "solver": "ipopt", "hessian": "limited-memory", "warm_multipliers": True,
                            "options": {**_LEAN, "ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                                        "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6}},
    "ipopt-exact-mx": {"graph": "MX", "solver": "ipopt", "hessian": "exact", "options": _LEAN},
    "ipopt-exact-sx": {"graph": "SX", "solver": "ipopt", "hessian": "exact", "options": _LEAN},
    "sqp-qrqp-mx": {"graph": "MX", "solver": "sqpmethod", "qpsol": "qrqp", "hessian": "exact", "options": _LEAN},
    "sqp-qrqp-sx": {"graph": "SX", "solver": "sqpmethod", "qpsol": "qrqp", "hessian": "exact", "options": _LEAN},
    "sqp-osqp-sx": {"graph": "SX", "solver": "sqpmethod", "qpsol": "osqp", "hessian": "exact", "options": _LEAN},
    "sqp-qrqp-lbfgs-mx": {"graph": "MX", "solver": "sqpmethod", "qpsol": "qrqp", "hessian": "limited-memory",
                          "options": _LEAN},
}
#: The variant the policy flies (:class:`companion.mpc_fisher.FisherDriftMpc` builds only this one). Since issue 14
#: the flown class itself has the L-BFGS history of 20 and the extended augmented system (they are in the
#: options every variant starts from) and the scenario structure of :meth:`ScenarioMpc._problem`; the
#: figures above predate both.
FLOWN_VARIANT = "ipopt-lbfgs-sx-callback"


def variant_class(base: type[FisherDriftMpc], variant: str, codegen_dir: Path | None = None) -> type[FisherDriftMpc]:
    """``base`` (the flown class, or a class derived from it) with the NLP built and solved as ``variant`` says
    (an entry of :data:`SOLVER_VARIANTS`), compiled to C in ``codegen_dir`` if given. Its constructor takes the
    base's arguments."""
    if variant not in SOLVER_VARIANTS:
        raise ValueError(f"solver variant: must be one of {tuple(SOLVER_VARIANTS)} (got {variant!r})")
    spec = SOLVER_VARIANTS[variant]

    class WithVariant(base):
        solver_variant = variant
        compiled_recursion = spec.get("recursion", "graph") == "compiled"
        _parameter_vector: casadi.DM | None = None

        def _problem(self, w_eco: float, sym=casadi.SX, moments_of=None):
            sym = casadi.SX if spec["graph"] == "SX" else casadi.MX
            if spec.get("field", "gather") == "callback":
                return super()._problem(w_eco, sym)
            wrapped = spec.get("wrapped", False)
            return super()._problem(w_eco, sym, moments_of=gather_moments(self._field, sym, wrapped))

        def _field_symbols(self, sym) -> list:
            if spec.get("field", "gather") == "callback":
                return []
            return [sym.sym("field_slots", 2 * SLOT_PARAMETERS)] + [
                sym.sym(f"field_{label}", self._field.coefficients_per_slot) for label in ("a", "b")]

        def _parameters(self, posterior, step_parameters: np.ndarray, blur_floor_m: float = 0.0):
            if spec.get("field", "gather") == "callback":
                return super()._parameters(posterior, step_parameters, blur_floor_m)
            return self._gather_parameters(self._update_field(posterior, blur_floor_m), step_parameters)

        def _gather_parameters(self, changed: list[int], step_parameters: np.ndarray) -> casadi.DM:
            """The step's parameters, the slots' and both coefficient blocks: one ``casadi.DM`` kept between steps,
            only its changed parts written (a fresh vector of ~10⁵ values costs ~10 ms to convert per solve)."""
            field = self._field
            n_coefficients = field.coefficients_per_slot
            parameters = self._parameter_vector
            if parameters is None:
                size = step_parameters.size + 2 * SLOT_PARAMETERS + 2 * n_coefficients
                parameters = self._parameter_vector = casadi.DM.zeros(size, 1)
                changed = [0, 1]
            slots = np.concatenate([step_parameters, field.slot_parameters()])
            parameters[:slots.size] = slots
            for slot in changed:
                first = slots.size + slot * n_coefficients
                parameters[first:first + n_coefficients] = field.slot_coefficients(slot)
            return parameters

        def _nlp_solver(self, name: str, nlp: dict, ipopt_options: dict):
            options = variant_options(spec, ipopt_options)
            solver = None
            if codegen_dir is not None:
                solver = compiled_solver(Path(codegen_dir), name, spec, nlp, options)
            if solver is None:
                solver = casadi.nlpsol(name, spec["solver"], nlp, options)
            return WarmMultipliers(solver, self) if spec.get("warm_multipliers") else solver

    WithVariant.__name__ = f"{base.__name__}[{variant}]"
    return WithVariant


def variant_options(spec: dict, ipopt_options: dict) -> dict:
    """The nlpsol options of a variant: the flown Ipopt options with the variant's Hessian, or sqpmethod's
    (eigen-reflect convexification and a 10-step line search); then the variant's own."""
    if spec["solver"] == "ipopt":
        options = {key: value for key, value in ipopt_options.items() if key != "calc_lam_p"}
        options["ipopt.hessian_approximation"] = spec["hessian"]
    else:
        qp_options = {"qrqp": {"print_iter": False, "print_header": False, "print_info": False,
                               "error_on_fail": False},
                      "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 4000},
                               "error_on_fail": False}}[spec["qpsol"]]
        options = {"print_time": False, "qpsol": spec["qpsol"], "qpsol_options": qp_options,
                   "hessian_approximation": spec["hessian"], "max_iter_ls": 10, "max_iter": 100,
                   "tol_pr": 1e-6, "tol_du": 1e-6, "print_header": False, "print_iteration": False,
                   "print_status": False, "error_on_fail": False}
        if spec["hessian"] == "exact":
            options["convexify_strategy"] = "eigen-reflect"
    options.update(spec.get("options", {}))
    return options


def gather_window_spline(xi_n, xi_e, coefficients, n_cells: int):
    """The bicubic B-spline of coefficients ``C[m, a, b]`` (flat ``m K² + a K + b``, ``K = n + 3``) at local node
    coordinates ``ξ`` (MX rows (1, S)), clamped to ``[0, n]``: ``(5, S)``. Cell ``i = min(⌊ξ⌋, n - 1)`` uses
    ``C[i:i+4]`` with the uniform cubic weights ``w(u) = (1, u, u², u³) P``
    (:data:`terrain.terrain_map.CUBIC_BSPLINE_POWER_MATRIX`), gathered by a symbolic index.

    An expression, not a ``Function``: a call node copies its inputs into its own work vector, ~10⁵
    coefficients per call (measured: 0.63 ms per objective evaluation with a call per stage, against
    0.10 ms for the old baked-in spline)."""
    k = n_cells + 3
    n_points = xi_n.shape[1]
    power = casadi.DM(CUBIC_BSPLINE_POWER_MATRIX.T)

    def cell_and_weights(xi):
        cell = casadi.fmin(casadi.fmax(casadi.floor(xi), 0), n_cells - 1)
        u = casadi.fmin(casadi.fmax(xi - cell, 0), 1)
        return cell, casadi.mtimes(power, casadi.vertcat(casadi.DM.ones(1, n_points), u, u * u, u * u * u))

    row, wu = cell_and_weights(xi_n)
    col, wv = cell_and_weights(xi_e)
    offsets = np.array([[m * k * k + a * k + b] for m in range(N_MOMENTS) for a in range(4) for b in range(4)], float)
    index = casadi.repmat(casadi.DM(offsets), 1, n_points) + casadi.repmat(row * k + col, offsets.size, 1)
    weights = casadi.vertcat(*[wu[a, :] * wv[b, :] for a in range(4) for b in range(4)])
    products = coefficients[index] * casadi.repmat(weights, N_MOMENTS, 1)
    return casadi.mtimes(casadi.sparsify(casadi.DM(np.kron(np.eye(N_MOMENTS), np.ones((1, 16))))), products)


def gather_field(window, north, east, slot_parameters, coefficients_a, coefficients_b):
    """The ``gather`` field ``E[m]`` (5, S) at MX rows ``north``, ``east`` (1, S) from its NLP parameters: the two
    slots' :func:`gather_window_spline`, weighted."""
    total = 0
    for slot, coefficients in enumerate((coefficients_a, coefficients_b)):
        origin_n, origin_e, inverse_spacing, weight = (slot_parameters[slot * SLOT_PARAMETERS + i] for i in range(4))
        total += weight * gather_window_spline((north - origin_n) * inverse_spacing,
                                               (east - origin_e) * inverse_spacing, coefficients, window.n_cells)
    return total


def gather_moments(window, sym, wrapped: bool):
    """``moments_of(north (1, S), east (1, S), field) -> (5, S)`` for :meth:`FisherDriftMpc._problem`: the ``gather``
    field on whole rows (an MX graph), or as a call node: once per point (``wrapped``) or, in an SX graph, on all
    points (its symbolic index into the coefficients exists only in MX)."""

    def moments_of(north, east, field):
        if sym is not casadi.SX and not wrapped:
            return gather_field(window, north, east, *field)
        points = 1 if wrapped else north.shape[1]
        rows = [casadi.MX.sym(label, 1, points) for label in ("north", "east")]
        parameters = [casadi.MX.sym(f"p{i}", f.shape[0]) for i, f in enumerate(field)]
        function = casadi.Function("information_window", rows + parameters, [gather_field(window, *rows, *parameters)],
                                   {"never_inline": True})
        if wrapped:
            return casadi.horzcat(*[function(north[:, j], east[:, j], *field) for j in range(north.shape[1])])
        return function(north, east, *field)

    return moments_of


class WarmMultipliers:
    """A solver that also warm-starts the constraint multipliers (Ipopt's warm-start point): the last solved
    step's ``lam_g``, shifted as the plan is (the bounds on ``u_i``, the drift constraint, the seek set's
    ``T`` stages), whenever the policy warm-starts the plan too."""

    def __init__(self, solver, policy: FisherDriftMpc):
        self.solver, self.policy = solver, policy
        self.lam_g: np.ndarray | None = None

    def __call__(self, **arguments):
        if self.lam_g is not None and self.policy._warm is not None:
            arguments["lam_g0"] = self.lam_g
        solution = self.solver(**arguments)
        stats = self.solver.stats()
        if stats.get("success", False) or stats.get("return_status") == "Solved_To_Acceptable_Level":
            T = self.policy.horizon
            lam = np.asarray(solution["lam_g"]).reshape(-1)
            shifted = [lam[1:T], lam[T - 1:T]]
            if lam.size > T:
                shifted += [lam[T:T + 1], lam[T + 2:], lam[-1:]]
            self.lam_g = np.concatenate(shifted)
        else:
            self.lam_g = None
        return solution

    def stats(self):
        return self.solver.stats()


def compiled_solver(codegen_dir: Path, name: str, variant: dict, nlp: dict, options: dict):
    """The solver on C code of the NLP's functions, compiled once and cached in ``codegen_dir``.

    The cache key is a SHA-256 of the CasADi version, the Hessian choice and the serialised NLP
    (every constant in it included: the map's B-spline, the drift samples, the target), so a
    cached library is used only for the very problem it was generated from. The C file holds the
    B-spline tables: on the jacksboro map about 600 MB of C, 2-3 minutes and 5.5 GB of memory for
    ``gcc -O1``, a 200 MB library. Returns None (the caller builds the usual solver) when no
    compiler works.
    """
    if variant.get("field", "gather") == "callback" or variant.get("recursion") == "compiled":
        log.warning("%s: a CasADi callback (the compiled field or recursion) has no C code: solving without code "
                    "generation", name)
        return None
    key = hashlib.sha256()
    key.update(f"{casadi.__version__} {variant['solver']} {variant['hessian']}".encode())
    key.update(casadi.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize().encode())
    library = codegen_dir / f"{name}_{key.hexdigest()[:24]}.so"
    if not library.exists():
        compiler = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
        if compiler is None:
            log.warning("codegen_dir given but no C compiler found: solving without code generation")
            return None
        codegen_dir.mkdir(parents=True, exist_ok=True)
        symbolic = casadi.nlpsol(name, variant["solver"], nlp, options)
        started = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=codegen_dir) as scratch:
            generator = casadi.CodeGenerator(f"{name}.c")
            generator.add(symbolic.oracle())  # "nlp": nlpsol loads it first, then its derivatives
            for function in symbolic.get_function():
                generator.add(symbolic.get_function(function))
            source = Path(generator.generate(scratch + os.sep))
            built = Path(scratch) / library.name
            try:
                subprocess.run([compiler, "-O1", "-fPIC", "-shared", str(source), "-o", str(built)], check=True,
                               capture_output=True)
            except (OSError, subprocess.CalledProcessError) as exc:
                log.warning("compiling the MPC's C code failed (%s): solving without code generation", exc)
                return None
            os.replace(built, library)  # atomic: a concurrent build never loads half a library
        log.info("%s: C code compiled in %.0f s -> %s", name, time.perf_counter() - started, library)
    return casadi.nlpsol(name, variant["solver"], str(library), options)
