"""The solve: one compiled program per free set, solver and data shape.

`"varpro"` runs `_varpro.varpro`. The other solvers are optimistix's (`_optimistix`,
imported when one is used), on all free parameters at once, through its public
entry points (`optx.least_squares`, `optx.minimise`) with `Recording`, a solver
that wraps the chosen one and keeps each accepted iterate in its state: the history
needs no host callback, so the program can be kept between processes.

Their coordinates (`Coordinates`, in `_coordinates`): `"lm"` (Levenberg-Marquardt with Moré's scaling,
`_lm`) works on the coefficients themselves, kept >= 0 as $\\rho = |z|$ (the model
is even in z, so a coefficient reaches 0, to the solver's tolerance, and can leave
it again; in log space 0 is infinitely far), on $u = \\log s$,
and measures the specular coefficient by the highlight it makes at the brightest
fitted point, $\\rho_s x_{max}^s$, rather than by $\\rho_s$: the image is nearly a
function of that product when few pixels see the highlight, and in $(\\rho_s, s)$
the valley along it is curved so that a local solver crawls. `"gauss_newton"`,
`"dogleg"` and `"bfgs"` work in log space ($\\rho = e^z$, $s = e^u$). Every solver
keeps $s$ in `S_BOUNDS` (u is reflected at the bounds, `Coordinates.log_s`) and
reports an answer on a bound.

Each program also returns the varpro profile (`_varpro.Profile`): for varpro its
own scan, for the others the scan and optimum that varpro finds, so that `fit` can
say when a solver stopped above the least RSS (a local minimum).

Only when a caller asks for live progress (`progress=` in `fit`) does the
program report each iteration to the host (`jax.debug.callback`), and then the
history's times are measured rather than spread evenly over the solve.

Programs are compiled ahead of time (`jax.jit(...).lower(...).compile()`, so that
`fit` can report the compile time apart) and kept in `ProgramCache`, keyed by
everything static; nothing about a running fit lives at module level, so fits in
two threads do not interfere.
"""


import jax

from .._cache import ProgramCache
from ._coordinates import SOLVERS as SOLVERS
from ._coordinates import natural_residual as natural_residual  # tests/test_stability.py, experiments/stability.py
from ._params import FreeSet
from ._varpro import varpro

#: Why a solve stopped.
REASONS = {
    0: "tolerances met",
    1: "step limit reached",
    2: "a non-finite value appeared",
    3: "the solver failed",
}


def program(fs: FreeSet, solver: str, rtol: float, atol: float, max_steps: int, live: bool):
    """The whole solve as one function of (data, base, start[, token]), to be compiled once.

    It returns `(v, iterations, code, at_bound, (history_v, history_rmse), profile)`."""

    def run(data, base, v0, token=None):
        if solver == "varpro":
            out = varpro(fs, data, base, max_steps, rtol, atol, token=token)
        else:
            from ._optimistix import solve  # optimistix is imported when it is used (0.15 s)

            out = solve(fs, solver, rtol, atol, max_steps, data, base, v0, token)
        return out

    if live:
        return run
    return lambda data, base, v0: run(data, base, v0, None)


# -- compiled programs ---------------------------------------------------------------------


def shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((l.shape, str(l.dtype)) for l in leaves)


PROGRAMS = ProgramCache()
