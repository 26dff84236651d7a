"""Honest cache keys: a stage is keyed on its inputs and on the code it actually runs.

The code of a task is the source of its own module and of every module of this repository
(``clusterte``, ``tasks``) that it imports, transitively, found by reading the import
statements (imports under ``if TYPE_CHECKING:`` are types only and do not count) and the
modules a module names in a module-level ``__lazy_imports__`` tuple (imported later by name,
e.g. the method registry's builders: :mod:`clusterte.methods._builtin`). Docstrings and
comments are not code: the hash is taken over the syntax tree without them. So a planner fix
re-runs the stages that plan, a docstring edit re-runs nothing, and no date has to be bumped by
hand.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from prefect.cache_policies import CachePolicy
from pydantic import BaseModel

from clusterte import numerics

# The registry's module, not the package: the table and its builders are code of the stages that
# build agents (they import it), not of every stage.
from clusterte.methods._registry import plugin_fingerprint

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("clusterte", "tasks")


def _module_file(root: Path, name: str) -> Path | None:
    parts = name.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = root.joinpath(*parts)
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


#: A module-level tuple of dotted module names that a module imports by name at run time.
LAZY_IMPORTS = "__lazy_imports__"


def _lazy_imports(tree: ast.Module) -> set[str]:
    """The string constants of a module-level ``__lazy_imports__ = (...)``."""
    found: set[str] = set()
    for node in tree.body:
        if not isinstance(node, ast.Assign | ast.AnnAssign):
            continue
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        if not any(isinstance(t, ast.Name) and t.id == LAZY_IMPORTS for t in targets):
            continue
        if not isinstance(node.value, ast.Tuple | ast.List) or not all(
            isinstance(e, ast.Constant) and isinstance(e.value, str) for e in node.value.elts
        ):
            raise ValueError(f"{LAZY_IMPORTS} must be a tuple of module names (string literals)")
        found.update(e.value for e in node.value.elts)
    return found


def _imports(tree: ast.Module, module: str, is_package: bool) -> set[str]:
    """Dotted names of the modules ``tree`` imports at run time (absolute and relative, and its
    ``__lazy_imports__``)."""
    found: set[str] = _lazy_imports(tree)
    package = module if is_package else module.rpartition(".")[0]

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and _is_type_checking(node.test):
                visit(node.orelse)
                continue
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = package.split(".")
                    anchor = anchor[: len(anchor) - node.level + 1]
                    base = ".".join([*anchor, node.module] if node.module else anchor)
                else:
                    base = node.module or ""
                found.add(base)
                # `from pkg import submodule` imports the submodule too.
                found.update(f"{base}.{alias.name}" for alias in node.names)
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.stmt):
                    visit([child])

    visit(tree.body)
    return found


def _strip_docstrings(tree: ast.Module) -> ast.Module:
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if (
                body
                and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)
            ):
                node.body = body[1:] or [ast.Pass()]
    return tree


@lru_cache(maxsize=1024)
def _parse(path: Path, mtime_ns: int, size: int) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _tree(path: Path) -> ast.Module:
    """The parsed file, re-read only when it changed on disk."""
    st = path.stat()
    return _parse(path, st.st_mtime_ns, st.st_size)


def module_closure(module: str, root: Path = REPO) -> dict[str, Path]:
    """Every repository module that ``module`` runs: itself and what it imports, transitively.

    Parameters
    ----------
    module : dotted module name, e.g. ``"tasks.evolve"``.
    root : repository root holding the packages ``clusterte`` and ``tasks``.

    Returns
    -------
    ``{dotted name: file}``, sorted by name.
    """
    seen: dict[str, Path] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(Path(root), name)
        if path is None:
            continue
        seen[name] = path
        todo.extend(_imports(_tree(path), name, path.name == "__init__.py"))
    return dict(sorted(seen.items()))


@lru_cache(maxsize=1024)
def _code_dump(path: Path, mtime_ns: int, size: int) -> str:
    tree = _strip_docstrings(ast.parse(path.read_text(), filename=str(path)))
    return ast.dump(tree)


def code_hash(module: str, root: Path = REPO) -> str:
    """Hash of the code (not docstrings or comments) of ``module``'s closure."""
    h = hashlib.sha256()
    for name, path in module_closure(module, root).items():
        st = path.stat()
        h.update(name.encode())
        h.update(_code_dump(path, st.st_mtime_ns, st.st_size).encode())
    return h.hexdigest()[:16]


def token(value: Any) -> Any:
    """A JSON-able, stable stand-in of a task input (configs, artifacts, paths, arrays)."""
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        cache_token = getattr(value, "cache_token", None)
        if callable(cache_token):
            return cache_token()
        return {f.name: token(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, pd.DataFrame):
        return value.to_json(orient="split", double_precision=15)
    if isinstance(value, np.ndarray):
        return hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest() + str(value.shape)
    if isinstance(value, dict):
        return {str(k): token(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [token(v) for v in value]
    return value


def content_key(*parts: Any) -> str:
    """A short stable hash of some values (see :func:`token`)."""
    blob = json.dumps(token(list(parts)), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def stage_key(module: str, *parts: Any) -> str:
    """The content key of a stage: its inputs, the code of ``module``'s closure, the numeric
    mode it runs under (a native-mode result is not a portable one) and the sources of any
    method plugins loaded (:func:`clusterte.methods.plugin_fingerprint`; none: no part)."""
    plugins = plugin_fingerprint()
    return content_key(code_hash(module), numerics.key(), *parts, *([plugins] if plugins else []))


def task_key(task: Any, *parts: Any) -> str:
    """The content key of what ``task`` (a Prefect task) computes from ``parts``: the inputs and
    the code the task runs (its module's closure), as :class:`StageCache` keys the task itself.
    Flows name their output directories with it, so the key belongs to the task, not to a
    module name spelled out in the flow."""
    return stage_key(task.fn.__module__, *parts)


@dataclasses.dataclass
class StageCache(CachePolicy):
    """Prefect cache policy: the task's inputs (minus ``exclude``) and its module's code.

    Inputs that cannot change a result (worker counts, a Dask address) are excluded by name.
    """

    exclude: tuple[str, ...] = ("workers", "dask_address")

    def compute_key(
        self,
        task_ctx: Any,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        kept = {k: v for k, v in (inputs or {}).items() if k not in self.exclude}
        return stage_key(task_ctx.task.fn.__module__, task_ctx.task.name, kept)


STAGE_CACHE = StageCache()
