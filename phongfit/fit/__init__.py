"""Material fitting: `fit(scene, target, free=...)`.

The layers, each in its own module: `_params` (the free parameters as a masked
pytree), `_model` (the precomputed image model, through the same shading-point
recipes as `render`), `_varpro` (variable projection: exact NNLS for the linear
unknowns and a bounded 1-D refinement of log s; its scan is the profile that
certifies every solver), `_lm` (Levenberg-Marquardt with Moré's scaling, an
optimistix solver), `_solve` (the compiled programs), `_optimistix` (optimistix's
solvers with a recorded history, imported when one is used), `_report` (statistics, the verdict and warnings judged from the
fit, `FitResult`) and `_fit` (`fit` itself).
"""

from ._fit import fit as fit
from ._params import DEFAULT_FREE as DEFAULT_FREE
from ._params import FitError as FitError
from ._report import FitResult as FitResult
from ._solve import SOLVERS as SOLVERS

__all__ = ["fit", "FitResult", "FitError", "SOLVERS", "DEFAULT_FREE"]
