"""The one table of methods: registration, lookup and the groups every stage reads.

Built-in methods are registered by :mod:`clusterte.methods._builtin` in report order. More
can be registered in process (:func:`register`) or, so that worker processes and the field
service see them too, by naming their modules in ``CLUSTERTE_METHOD_PLUGINS`` (comma
separated, importable; each registers its methods when imported). Their sources are part of
every stage's cache key (:func:`plugin_fingerprint`).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from clusterte.methods._spec import MethodSpec

__all__ = [
    "PLUGINS_ENV",
    "method_names",
    "method_spec",
    "methods_where",
    "plugin_fingerprint",
    "register",
    "specs",
    "unregister",
]

#: The environment variable naming modules that register more methods.
PLUGINS_ENV = "CLUSTERTE_METHOD_PLUGINS"

_REGISTRY: dict[str, MethodSpec] = {}
_BUILTIN: set[str] = set()
_LOADED_PLUGINS: dict[str, str] = {}  # module -> sha256 of its source


def register(spec: MethodSpec, *, replace: bool = False, _builtin: bool = False) -> MethodSpec:
    """Add ``spec`` to the table (after every method registered before it); returns it.

    Raises
    ------
    ValueError
        If a method of that name exists and ``replace`` is False, or it is a built-in.
    """
    if not isinstance(spec, MethodSpec):
        raise TypeError(f"register takes a MethodSpec, got {type(spec).__name__}")
    if spec.name in _REGISTRY and (not replace or spec.name in _BUILTIN):
        raise ValueError(f"method {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    if _builtin:
        _BUILTIN.add(spec.name)
    return spec


def unregister(name: str) -> None:
    """Remove a method registered with :func:`register` (built-ins stay)."""
    if name in _BUILTIN:
        raise ValueError(f"method {name!r} is built in")
    _REGISTRY.pop(name, None)


@functools.lru_cache(maxsize=16)
def _named_modules(value: str) -> tuple[str, ...]:
    return tuple(filter(None, (m.strip() for m in value.split(","))))


def _load_plugins() -> None:
    """Import every module ``PLUGINS_ENV`` names that is not loaded yet (called by every
    lookup: the variable may change in process, and a module whose import failed is retried)."""
    for module in _named_modules(os.environ.get(PLUGINS_ENV, "")):
        if module in _LOADED_PLUGINS:
            continue
        spec = importlib.util.find_spec(module)
        if spec is None or spec.origin is None:
            raise ImportError(f"{PLUGINS_ENV} names {module!r}, which cannot be imported")
        digest = hashlib.sha256(Path(spec.origin).read_bytes()).hexdigest()
        importlib.import_module(module)
        _LOADED_PLUGINS[module] = digest  # only once it imported: a failed one is retried


def specs() -> Iterator[MethodSpec]:
    """Every registered method, in report order."""
    _load_plugins()
    return iter(tuple(_REGISTRY.values()))


def method_names() -> tuple[str, ...]:
    """Every method's name, in report order."""
    return tuple(s.name for s in specs())


def method_spec(name: str) -> MethodSpec:
    """The spec of ``name``.

    Raises
    ------
    ValueError
        Naming the registered methods, if ``name`` is not one.
    """
    _load_plugins()
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(_REGISTRY)}") from None


def methods_where(predicate: Callable[[MethodSpec], bool], among=None) -> tuple[str, ...]:
    """The names of the methods (of ``among``, in its order; default all) whose spec satisfies
    ``predicate``."""
    names = method_names() if among is None else tuple(among)
    return tuple(m for m in names if predicate(method_spec(m)))


def plugin_fingerprint() -> tuple[tuple[str, str], ...]:
    """(module, sha256 of its source) of every plugin module loaded: empty without plugins."""
    _load_plugins()
    return tuple(sorted(_LOADED_PLUGINS.items()))
