"""Deprecation helper: renamed public names keep working for a release, with a warning."""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["deprecated", "deprecated_alias"]

F = TypeVar("F", bound=Callable[..., Any])


def deprecated(replace_with: str, version: str) -> Callable[[F], F]:
    """Mark a callable as deprecated: calling it warns and names the replacement.

    Args:
        replace_with: the public name to use instead.
        version: the release in which the deprecated name will be removed.

    Example:
        >>> @deprecated(replace_with="new_function", version="0.3.0")
        ... def old_function():
        ...     return 1
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     old_function()
        ...     "new_function" in str(caught[0].message)
        1
        True
    """

    def decorate(func: F) -> F:
        message = f"{func.__qualname__} is deprecated and will be removed in nightday {version}; use {replace_with}"

        @functools.wraps(func)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            warnings.warn(message, DeprecationWarning, stacklevel=2)
            return func(*args, **kwargs)

        wrapper.__doc__ = f"Deprecated: use :obj:`{replace_with}` (removed in {version}).\n\n{func.__doc__ or ''}"
        return wrapper  # type: ignore[return-value]

    return decorate


def deprecated_alias(module_globals: dict[str, Any], old: str, new: str, version: str) -> Callable[[str], Any]:
    """Build a module ``__getattr__`` that serves ``old`` as ``new`` with a DeprecationWarning.

    Use in a public module after a rename::

        __getattr__ = deprecated_alias(globals(), "OldName", "NewName", "0.3.0")

    Example:
        >>> getter = deprecated_alias({"NewName": 42}, "OldName", "NewName", "0.3.0")
        >>> import warnings
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore")
        ...     getter("OldName")
        42
    """

    def __getattr__(name: str) -> Any:
        if name == old:
            warnings.warn(f"{old} is deprecated and will be removed in nightday {version}; use {new}",
                          DeprecationWarning, stacklevel=2)
            return module_globals[new]
        raise AttributeError(f"module has no attribute {name!r}")

    return __getattr__
