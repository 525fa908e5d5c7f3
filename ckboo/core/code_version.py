"""A hash of what a piece of code runs, not of where it lives: the job store's code key.

A stored result is read back only while its key is unchanged, and the key holds this hash. It
is taken over the modules the code runs with: the roots and what they import from the project
(``ckboo`` and ``solvers``), transitively, imports inside functions included. Each module is
parsed and reduced to what executes: import statements, docstrings and ``__all__`` left out,
comments, formatting and line numbers never seen. Each remaining top-level statement (a
function, a class, a constant) is hashed on its own, and the sorted hashes are hashed
together: moving a function or a whole module elsewhere, reordering a file or editing a
docstring keeps the key; a changed function body, class or constant changes it.

A package's ``__init__`` is part of the code of every module below it (it runs on import), but
its imports are not followed: ``solvers/__init__`` imports every solver, and one solver's jobs
must not depend on another's code.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
from collections.abc import Iterable, Mapping
from functools import cache, lru_cache
from pathlib import Path

PROJECT_PACKAGES = ("ckboo", "solvers")
# Modules the roots import whose code cannot change a result: this one (it computes the keys),
# and the validation of instance files, whose whole effect on a job is the validated instance,
# which every job key holds as its content hash.
NOT_RESULT_CODE = frozenset({__name__, "ckboo.core.validation"})


def package_dirs(packages: Iterable[str] = PROJECT_PACKAGES) -> dict[str, Path]:
    """Where each project package's files are, found without importing them."""
    out = {}
    for name in packages:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ImportError(f"project package {name!r} not found")
        out[name] = Path(spec.origin).parent
    return out


def module_file(name: str, roots: Mapping[str, Path]) -> Path | None:
    """The file of project module ``name`` (a package's ``__init__.py``), or None if ``name``
    is not a project module (a function or class imported from one, or another library)."""
    top, *rest = name.split(".")
    if top not in roots:
        return None
    base = roots[top].joinpath(*rest)
    for f in (base.with_suffix(".py") if rest else None, base / "__init__.py"):
        if f is not None and f.is_file():
            return f
    return None


def imported_modules(tree: ast.Module, module: str, is_package: bool) -> set[str]:
    """Every name an import statement of ``tree`` could make a module of (absolute dotted
    names; a ``from a import b`` gives both ``a`` and ``a.b``)."""
    package = module if is_package else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = parts[: len(parts) - (node.level - 1)]
                base = ".".join([*parent, *([base] if base else [])])
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


class _Strip(ast.NodeTransformer):
    """Drops what does not execute: imports (the closure follows them instead), docstrings."""

    def visit_Import(self, node: ast.AST) -> None:
        return None

    visit_ImportFrom = visit_Import

    def _body(self, node: ast.AST) -> ast.AST:
        self.generic_visit(node)
        body = node.body  # type: ignore[attr-defined]
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            body = body[1:]
        node.body = body or [ast.Pass()]  # type: ignore[attr-defined]
        return node

    visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = _body


def statement_hashes(source: str, filename: str = "<source>") -> list[str]:
    """sha256 of each top-level statement of ``source`` once imports and docstrings are gone
    (the module docstring and ``__all__`` too)."""
    return list(_parsed(source, filename, "", False)[1])


@lru_cache(maxsize=1024)
def _parsed(source: str, filename: str, module: str, is_package: bool
            ) -> tuple[frozenset[str], tuple[str, ...]]:
    """(the names ``source``'s imports could make modules of, its statement hashes), from one
    parse, kept per content: every solver's key reads the same core modules."""
    tree = ast.parse(source, filename)
    imports = frozenset(imported_modules(tree, module, is_package)) if module else frozenset()
    return imports, tuple(_hashes(tree))


def _hashes(tree: ast.Module) -> list[str]:
    body = tree.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
            and isinstance(body[0].value.value, str):
        body = body[1:]
    out = []
    for stmt in body:
        if isinstance(stmt, ast.Assign) and [getattr(t, "id", None) for t in stmt.targets] == ["__all__"]:
            continue
        kept = _Strip().visit(stmt)
        if kept is None:
            continue
        out.append(hashlib.sha256(ast.dump(kept, annotate_fields=True).encode()).hexdigest())
    return out


def closure(roots: Iterable[str], dirs: Mapping[str, Path] | None = None) -> dict[str, Path]:
    """The project modules the ``roots`` run with, name -> file: the roots, what they import
    (followed), and the ``__init__`` of every package on the way (read, not followed)."""
    dirs = package_dirs() if dirs is None else dirs
    found: dict[str, Path] = {}
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in found:
            continue
        f = module_file(name, dirs)
        if f is None:
            continue
        found[name] = f
        parts = name.split(".")
        for k in range(1, len(parts)):  # the packages above run first, on every import
            parent = ".".join(parts[:k])
            if parent not in found and (init := module_file(parent, dirs)) is not None:
                found[parent] = init
        if f.name == "__init__.py" and name not in roots:
            continue  # a package imported for its submodules: read, not followed
        imports, _ = _parsed(f.read_text(encoding="utf-8"), str(f), name, f.name == "__init__.py")
        todo += sorted(imports - set(found))
    return {n: f for n, f in found.items() if n not in NOT_RESULT_CODE}


def code_version(*roots: str, dirs: Mapping[str, Path] | None = None,
                 extra_files: Iterable[Path] = ()) -> str:
    """sha256 over the statements of everything ``roots`` run with (:func:`closure`), as a
    sorted multiset: independent of file names and places. ``extra_files``: code outside the
    project packages (a plugin's module) that belongs to the same result."""
    named = {f: (name, f.name == "__init__.py") for name, f in closure(roots, dirs).items()}
    for f in extra_files:
        named.setdefault(Path(f), ("", False))
    hashes = sorted(h for f, (name, is_package) in named.items()
                    for h in _parsed(f.read_text(encoding="utf-8"), str(f), name, is_package)[1])
    return hashlib.sha256("\n".join(hashes).encode()).hexdigest()


@cache
def cached_code_version(*roots: str) -> str:
    """:func:`code_version` of the installed project, once per process."""
    return code_version(*roots)
