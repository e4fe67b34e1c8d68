"""The source code a stage's entries depend on, digested for its cache key.

A stage's key holds what it reads from the config, but two runs with the same config compute
different things when the code differs: a researcher edits ``SubvoxelLikelihood`` for an
ablation, or points ``guidance.schedules`` at a schedule of their own module, edits it and runs
again. Without the code in the key both got the earlier run's cached entries, silently.

The code is the stage module's and every ``_target_`` component's among its params, followed
through their imports (every ``import`` in the file, also inside functions, except under
``if TYPE_CHECKING:``) as far as the imports stay in local source: the project's science package
(``stages``) and any module whose file lies outside the interpreter's standard library and
installed packages (a user's own module or package). A ``_target_`` in an installed package
(a library, or one's own package installed without ``-e``) enters by its distribution's name
and version; the libraries the code imports are fixed by the environment, and the plumbing
(``pipeline``) decides where entries go, never what they hold. An
import of ``a.b`` depends on ``a/b.py``, not on the package ``a``'s ``__init__`` unless it is
``a`` that is imported (``from a import name``).

Each file enters as its syntax tree with docstrings removed (``ast.unparse``), so editing a
comment or a docstring keeps every cached entry. What the source cannot show still needs the
stage's ``version`` bumped by hand: a data file or C kernel a module reads, an installed
library's behaviour.
"""
from __future__ import annotations

import ast
import hashlib
import importlib.metadata
import importlib.util
import site
import sys
import sysconfig
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

SCIENCE_PACKAGE = "stages"
PLUMBING_PACKAGE = "pipeline"


def source_digest(module_names: Iterable[str]) -> str:
    """sha256 of the normalised source of every local module the named modules reach by import.

    A named module of an installed package (a ``_target_`` in a library, or in one's own package
    installed without ``-e``) enters by its distribution's name and version instead; the
    standard library, built-ins and modules made at run time without a file contribute nothing.
    """
    names = sorted(set(module_names))
    files = source_files(names)
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(f"{name}\0{_read(files[name]).text}\0".encode("utf-8"))
    for release in sorted({_distribution(name) for name in names if name not in files} - {""}):
        digest.update(f"installed\0{release}\0".encode("utf-8"))
    return digest.hexdigest()


def _distribution(name: str) -> str:
    """``name==version`` of the installed distribution providing a module's top-level package,
    '' for the standard library, the plumbing and what no distribution provides."""
    top = name.split(".", 1)[0]
    if top == PLUMBING_PACKAGE:
        return ""
    providers = sorted(set(_distributions().get(top, ())))
    return ",".join(f"{dist}=={_version(dist)}" for dist in providers)


@lru_cache(maxsize=1)
def _distributions() -> Mapping[str, list[str]]:
    """Top-level package -> the installed distributions providing it (read once a process)."""
    return importlib.metadata.packages_distributions()


@lru_cache(maxsize=None)
def _version(distribution: str) -> str:
    """An installed distribution's version."""
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def source_files(module_names: Iterable[str]) -> dict[str, Path]:
    """Every local module the named modules reach through imports (themselves included), with
    its file: what :func:`source_digest` digests."""
    files: dict[str, Path] = {}
    for name in module_names:
        files.update(_closure(name))
    return files


def target_modules(params: Mapping[str, Any]) -> set[str]:
    """The modules of every ``_target_`` among a stage's resolved params (a component node read
    whole, e.g. ``method`` or ``guidance``, or a ``*._target_`` key read alone)."""
    modules: set[str] = set()
    for key, value in params.items():
        if key.rsplit(".", 1)[-1] == "_target_" and isinstance(value, str):
            modules.add(_module_of(value))
        modules.update(_module_of(target) for target in _nested_targets(value))
    return modules


def _nested_targets(value: Any) -> Iterator[str]:
    """Every ``_target_`` string inside nested dicts and lists."""
    if isinstance(value, Mapping):
        for key, item in value.items():
            if key == "_target_" and isinstance(item, str):
                yield item
            else:
                yield from _nested_targets(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            yield from _nested_targets(item)


def _module_of(target: str) -> str:
    """The longest dotted prefix of a ``_target_`` path that is a module with a file (a class
    may be nested: ``pkg.mod.Outer.Inner``); the path without its last part when none is."""
    parts = target.split(".")
    for end in range(len(parts) - 1, 0, -1):
        name = ".".join(parts[:end])
        if _module_file(name) is not None:
            return name
    return ".".join(parts[:-1])


def _closure(name: str) -> dict[str, Path]:
    """Every local module reachable from ``name`` through imports, with its file."""
    found: dict[str, Path] = {}
    pending = [name]
    while pending:
        current = pending.pop()
        if current in found:
            continue
        path = _local_file(current)
        if path is None:
            continue
        found[current] = path
        pending.extend(_imports(current, path))
    return found


def _local_file(name: str) -> Path | None:
    """The file of a module that is local source (science package or outside installed code)."""
    top = name.split(".", 1)[0]
    if top == PLUMBING_PACKAGE:
        return None
    path = _module_file(name)
    if path is None or path.suffix != ".py":
        return None
    if top == SCIENCE_PACKAGE or not _is_installed(path):
        return path
    return None


def _module_file(name: str) -> Path | None:
    """A module's source file, found without importing anything: the loaded module's ``__file__``,
    else ``a/b.py`` or ``a/b/__init__.py`` under where the import system finds the top-level ``a``
    (a folder on ``sys.path``, or an editable install's finder), the same in every process."""
    module = sys.modules.get(name)
    loaded = getattr(module, "__file__", None) if module is not None else None
    if loaded:
        return Path(loaded).resolve()
    top, *rest = name.split(".")
    if not all(part.isidentifier() for part in (top, *rest)):
        return None
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    if not rest:
        return Path(spec.origin).resolve() if spec.has_location and spec.origin else None
    for location in spec.submodule_search_locations or ():
        base = Path(location).joinpath(*rest)
        for candidate in (base / "__init__.py", base.with_suffix(".py")):
            if candidate.is_file():
                return candidate.resolve()
    return None


@lru_cache(maxsize=1)
def _installed_roots() -> tuple[Path, ...]:
    """The folders of the standard library and of installed packages (site, user site, venv)."""
    paths = sysconfig.get_paths()
    roots = {paths[key] for key in ("stdlib", "platstdlib", "purelib", "platlib") if key in paths}
    roots.update(site.getsitepackages() if hasattr(site, "getsitepackages") else [])
    roots.add(site.getusersitepackages())
    return tuple(Path(root).resolve() for root in roots if root)


def _is_installed(path: Path) -> bool:
    """Whether a file lies in the standard library or among installed packages."""
    return any(path.is_relative_to(root) for root in _installed_roots())


def _file_state(path: Path) -> tuple[int, int]:
    """(mtime in ns, size) of a file: what keys the per-file caches, so an edit is seen."""
    stat = path.stat()
    return stat.st_mtime_ns, stat.st_size


@dataclass(frozen=True)
class _Source:
    """One state of a source file, parsed once: its text as its syntax tree prints it without
    docstrings (comments and layout gone), and the imports it runs, each ``(level, module,
    names)``: ``import a.b`` is ``(0, "a.b", ())``, ``from ..a import b`` is ``(2, "a", ("b",))``."""

    text: str
    imports: tuple[tuple[int, str, tuple[str, ...]], ...]


def _read(path: Path) -> _Source:
    """A file's :class:`_Source`, parsed again only after an edit."""
    return _parsed(path, *_file_state(path))


@lru_cache(maxsize=4096)
def _parsed(path: Path, mtime_ns: int, size: int) -> _Source:
    """The cached body of :func:`_read` for one state of the file (raw text and no imports when
    it does not parse)."""
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    except (SyntaxError, UnicodeDecodeError, ValueError):
        return _Source(path.read_bytes().decode("utf-8", errors="replace"), ())
    imports = tuple(_import_records(tree))
    _strip_docstrings(tree)
    return _Source(ast.unparse(tree), imports)


def _import_records(tree: ast.Module) -> Iterator[tuple[int, str, tuple[str, ...]]]:
    """The ``(level, module, names)`` of every import a tree runs, skipping what only type
    checkers import."""
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            yield from ((0, alias.name, ()) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            yield node.level, node.module or "", tuple(alias.name for alias in node.names if alias.name != "*")


def _strip_docstrings(tree: ast.Module) -> None:
    """Remove the docstring of the module and of every class and function, in place."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]


def _imports(name: str, path: Path) -> list[str]:
    """The absolute names of the modules a file imports (relative imports resolved against its
    package); ``from a import b`` names both ``a`` and ``a.b``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    names: list[str] = []
    for level, module, imported in _read(path).imports:
        base = _absolute(level, module, package)
        if base:
            names.append(base)
            names.extend(f"{base}.{item}" for item in imported)
    return names


def _absolute(level: int, module: str, package: str) -> str:
    """The absolute module of an import, '' when a relative one climbs out of the tree."""
    if not level:
        return module
    parts = package.split(".") if package else []
    if level - 1 > len(parts):
        return ""
    base = parts[: len(parts) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _runtime_nodes(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node of a tree except the bodies of ``if TYPE_CHECKING:`` blocks."""
    pending = [tree]
    while pending:
        node = pending.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                pending.extend(child.orelse)
            else:
                pending.append(child)


def _is_type_checking(test: ast.expr) -> bool:
    """``TYPE_CHECKING`` or ``typing.TYPE_CHECKING``."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")
