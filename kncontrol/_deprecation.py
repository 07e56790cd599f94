"""The one deprecation helper: every old name kncontrol still accepts goes through :func:`deprecated_alias`.

After python-control's ``_process_legacy_keyword``: the old name keeps working, and each use warns
with a :class:`FutureWarning` (shown to end users by default) that names the old and the new name.
The aliases routed here: ``evaluate(method=...)``'s old method names (``METHOD_ALIASES``), the CLI's
``--only`` (for ``--strategies``) and the module ``kncontrol.baselines`` (for ``kncontrol.control``).
"""
from __future__ import annotations

import warnings

__all__ = ["deprecated_alias", "resolve_alias"]


def deprecated_alias(old: str, new: str, *, stacklevel: int = 2) -> None:
    """Warn that ``old`` is a deprecated alias of ``new`` (a :class:`FutureWarning`).

    Parameters
    ----------
    old : str
        The old name, as the user wrote it (``"method='dense'"``, ``"--only"``, ``"kncontrol.baselines"``).
    new : str
        The name to use instead.
    stacklevel : int, default=2
        As in :func:`warnings.warn`, counted from the caller of this function: 2 points at the caller's caller.

    Examples
    --------
    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     deprecated_alias("--only", "--strategies")
    >>> caught[0].category.__name__, str(caught[0].message)
    ('FutureWarning', '--only is a deprecated alias of --strategies; use --strategies')
    """
    warnings.warn(f"{old} is a deprecated alias of {new}; use {new}", FutureWarning, stacklevel=stacklevel + 1)


def resolve_alias(value, aliases: dict, what: str, *, stacklevel: int = 2):
    """``aliases[value]`` with a :func:`deprecated_alias` warning if ``value`` is an old name, else ``value``.

    Parameters
    ----------
    value : object
        The value given (only a ``str`` can be an alias).
    aliases : dict
        ``{old name: new name}``.
    what : str
        The argument's name, for the warning (``"method"``).
    stacklevel : int, default=2
        As in :func:`deprecated_alias`.

    Examples
    --------
    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     resolve_alias("dense", {"dense": "reference"}, "method"), resolve_alias("auto", {}, "method")
    ('reference', 'auto')
    >>> str(caught[0].message)
    "method='dense' is a deprecated alias of method='reference'; use method='reference'"
    """
    if isinstance(value, str) and value in aliases:
        new = aliases[value]
        deprecated_alias(f"{what}={value!r}", f"{what}={new!r}", stacklevel=stacklevel + 1)
        return new
    return value
