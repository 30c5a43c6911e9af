"""Optional dependencies (extras) and the one-line error when one is missing (layer 1).

Driving needs neither pictures nor recordings, so matplotlib (``damn[viz]``) and
mcap (``damn[record]``) are extras. Code that needs one imports it inside
``with extra("viz"):`` (or calls :func:`require` before starting work); without
the package that raises :class:`MissingExtraError`, whose message names the
extra to install, and the ``damn`` command prints it as one line.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["EXTRAS", "MissingExtraError", "extra", "extra_of", "require"]

# extra -> the top-level packages it installs (pyproject.toml's optional-dependencies)
EXTRAS: dict[str, tuple[str, ...]] = {
    "viz": ("matplotlib",),
    "record": ("mcap",),
    "view": ("foxglove",),  # foxglove-sdk: `damn view`
    "certs": ("cryptography",),  # `damn certs`, the doctor's certificate checks
}


class MissingExtraError(ModuleNotFoundError):
    """A package of an extra is not installed; the message says what to install."""

    def __init__(self, package: str, extra: str, needed_for: str | None = None) -> None:
        what = f" (needed for {needed_for})" if needed_for else ""
        super().__init__(
            f"{package} is not installed{what}: pip install 'damn[{extra}]'", name=package
        )
        self.package = package
        self.extra = extra


def extra_of(module: str | None) -> tuple[str, str] | None:
    """``(package, extra)`` when ``module`` (dotted) belongs to an extra's package."""
    top = (module or "").split(".", 1)[0]
    for name, packages in EXTRAS.items():
        if top in packages:
            return top, name
    return None


@contextmanager
def extra(name: str, needed_for: str | None = None) -> Iterator[None]:
    """Turn a failed import of ``name``'s packages in the block into MissingExtraError."""
    try:
        yield
    except ModuleNotFoundError as e:
        found = extra_of(e.name)
        if found is None or found[1] != name or isinstance(e, MissingExtraError):
            raise
        raise MissingExtraError(found[0], name, needed_for) from None


def require(name: str, needed_for: str | None = None) -> None:
    """Raise MissingExtraError now unless every package of extra ``name`` is installed
    (without importing it: for commands that would otherwise fail only at the end)."""
    for package in EXTRAS[name]:
        if importlib.util.find_spec(package) is None:
            raise MissingExtraError(package, name, needed_for)
