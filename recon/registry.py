"""The solvers zcam knows: one table of `SolverSpec`s, the only place that maps a name to a solver.

Each entry declares everything about its solver (`recon.solvers.SolverSpec`): the function
that runs it, its default λ_rel, its memory model and setup cost for the estimate
(`recon.reconstruct.estimate_resources`), whether it needs eigenpairs (`rank`), the model paths
it can solve and the keyword options it takes. Everything that takes a solver's name (the
profile's `recon.solver`, `zcam reconstruct --solver`, `zcam.reconstruct(solver=...)`, a
sweep's settings, the estimate) looks it up here with `solver_spec`, which refuses an unknown
name in one line listing the registered ones (`solver_choices`), named as its reader knows it
(`solver` to a Python caller, `--solver` on the command line, `RUN: recon.solver` for a
profile's); nothing else dispatches on a name. `default_lambda_rel` gives the λ_rel of a
reconstruction that names none (`config.recon.ReconOptions.resolved` takes it: config checks a
name's shape alone, since it does not import recon).

A new solver is a module that defines its `SolverSpec` and calls `register_solver(spec)` (a
test may register one of its own; `unregister_solver` takes it out again). The built-in ones are
listed below: Tikhonov (CG), FISTA-L1, FISTA-TV (`recon.solvers`), SpaRSA-L1, the default
(`recon.sparsa`), and ADMM with each penalty (`recon.admm`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from zcam.config.errors import InputError
from zcam.config.names import option
from zcam.config.recon import AUTO, ReconSettings
from zcam.recon import admm, solvers, sparsa
from zcam.recon.operator import LinearOperator
from zcam.recon.regularization_choice import choose_lambda
from zcam.recon.solvers import SolverResult, SolverSpec

_SOLVERS: dict[str, SolverSpec] = {}


def register_solver(spec: SolverSpec) -> SolverSpec:
    """Add `spec` under its name; a name already taken is refused."""
    if spec.name in _SOLVERS:
        raise InputError(f"solver {spec.name}: already registered")
    _SOLVERS[spec.name] = spec
    return spec


def unregister_solver(name: str) -> None:
    """Take a registered solver out (a test's own, once it is done)."""
    solver_spec(name)
    del _SOLVERS[name]


def solver_names() -> tuple[str, ...]:
    """The registered names, in registration order."""
    return tuple(_SOLVERS)


def solver_choices() -> str:
    """`one of 'tikhonov', 'fista', …`: the registered names, as a message lists them."""
    return f"one of {', '.join(map(repr, _SOLVERS))}"


def solver_spec(name: str, field: str | None = None) -> SolverSpec:
    """The spec registered as `name`; an unknown name is refused in one line listing the
    registered ones, naming `field` (default: the `solver` option, `--solver` on the command
    line)."""
    spec = _SOLVERS.get(name) if isinstance(name, str) else None
    if spec is None:
        where = field if field is not None else option("solver")
        raise InputError(f"{where}: expected {solver_choices()}, got {name!r}")
    return spec


def default_lambda_rel(name: str) -> float:
    """The λ_rel the solver `name` takes when none is given (its entry's)."""
    return solver_spec(name).default_lambda_rel


def solve(
    op: LinearOperator,
    data: np.ndarray,
    settings: ReconSettings,
    *,
    noise: float | None = None,
    **options: Any,
) -> SolverResult:
    """Run the solver a profile's recon block names, with its lambda_rel (or the solver's
    default), iterations and tol; `options` go to the solver (its spec lists them, with
    `callback` and `progress`). lambda_rel "auto" chooses λ (`recon.regularization_choice`)
    with `noise`, E‖n‖² in the data's units (None: GCV)."""
    spec = solver_spec(settings.solver)
    loop = {key: options.pop(key) for key in ("callback", "progress", "tol") if key in options}
    spec.check_options(options)
    tol = loop.pop("tol", settings.tol)
    lambda_rel = settings.lambda_rel or spec.default_lambda_rel
    if lambda_rel == AUTO:
        _, result = choose_lambda(
            spec,
            op,
            data,
            iterations=settings.iterations,
            noise=noise,
            tol=tol,
            options=options,
        )
        return result
    return spec.solve(
        op,
        data,
        lambda_rel=float(lambda_rel),
        max_iterations=settings.iterations,
        tol=tol,
        **loop,
        **options,
    )


for _spec in (
    solvers.TIKHONOV,
    solvers.FISTA,
    solvers.TOTAL_VARIATION,
    sparsa.SPARSA,
    *admm.SPECS,
):
    register_solver(_spec)
