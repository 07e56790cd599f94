"""The toolbox's exceptions and warnings (public).

Every exception subclasses a built-in as well as :class:`KNControlError`, so
``except ValueError`` keeps working for callers that do not know kncontrol.
"""
from __future__ import annotations

__all__ = ["KNControlError", "NotFittedError", "SolverError", "StoreVersionError", "StateOutOfBoundsWarning",
           "TrustWarning", "SelectionEdgeWarning", "NonFiniteCostWarning"]


class KNControlError(Exception):
    """Base class of the toolbox's own exceptions."""


class NotFittedError(KNControlError, ValueError, AttributeError):
    """An estimator was used before ``fit``."""


class SolverError(KNControlError, RuntimeError):
    """A numerical solver failed in a way the caller must handle."""


class StoreVersionError(KNControlError, ValueError):
    """A snapshot store written in another format version than this kncontrol reads.

    Attributes ``path``, ``expected`` (the version this kncontrol writes and reads) and ``found``.

    Parameters
    ----------
    path : str or path-like
        The store or file.
    expected : int
        The format version this kncontrol reads.
    found : object
        The version found in the store.
    """

    def __init__(self, path, expected: int, found):
        self.path, self.expected, self.found = path, expected, found
        super().__init__(f"{path}: snapshot store format version {found!r}, but this kncontrol reads version "
                         f"{expected}; rewrite the store with this version (Snapshots.save) or open it with the "
                         "kncontrol that wrote it")


class TrustWarning(UserWarning):
    """A result the model cannot vouch for: read its diagnostics before using it.

    Raised, for example, by :func:`kncontrol.synthesize` when the predicted cost of the
    law disagrees between formulations, when the law lies outside the data's support, or
    when the held-out cost prediction error is large.
    """


class StateOutOfBoundsWarning(UserWarning):
    """A state lies outside the declared state box."""


class SelectionEdgeWarning(RuntimeWarning):
    """Model selection chose an end point of its grid and could not move past it.

    ``fit_info_.grid_edges`` records which parameter, which end, and what was done (the scale
    searches are extended first; the warning comes when the optimum still lies beyond them).
    """


class NonFiniteCostWarning(RuntimeWarning):
    """Some predicted costs of an ``evaluate`` overflowed (the values stay as they are, ``inf`` or ``nan``).

    :func:`kncontrol.synthesize` filters this category, leaves such candidates out and counts them
    (``diagnostics.n_excluded``); a caller may filter it the same way.
    """
