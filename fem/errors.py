"""The one exception the solver raises."""

from __future__ import annotations

__all__ = ["FEMError"]


class FEMError(RuntimeError):
    """Bad input or a solve that failed.

    The message names the problem and how to fix it.  A failed solve also carries
    ``result`` (the last converged state as a :class:`fem.solver.Result` with
    ``converged=False``) and ``state_path`` (the ``.npz`` file it was saved to).
    """

    def __init__(self, message: str, *, result=None, state_path=None):
        super().__init__(message)
        self.result = result
        self.state_path = state_path
