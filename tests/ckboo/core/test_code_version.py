"""The code key follows what a solver runs, not where its code lives."""

import shutil
from pathlib import Path

import pytest

from ckboo.core.code_version import (
    NOT_RESULT_CODE,
    closure,
    code_version,
    module_file,
    package_dirs,
    statement_hashes,
)
from ckboo.core.feasibility import infeasibility_reason

ROOTS = ("solvers.heuristic", "ckboo.runner.jobs")


@pytest.fixture
def tree(tmp_path: Path) -> dict[str, Path]:
    """A copy of the project's packages (their Python files) to move things around in."""
    out = {}
    for name, src in package_dirs().items():
        dst = tmp_path / name
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pt", "*.png",
                                                                "*.csv", "*.json", "*.md"))
        out[name] = dst
    return out


def _rewrite(root: Path, old: str, new: str) -> None:
    for f in root.rglob("*.py"):
        text = f.read_text()
        if old in text:
            f.write_text(text.replace(old, new))


def test_moving_a_module_into_a_new_package_keeps_the_key(tree):
    before = code_version(*ROOTS, dirs=tree)
    assert before == code_version(*ROOTS)  # the copy is the project
    old = infeasibility_reason.__module__  # a module every job runs (the instance imports it)
    assert old in closure(ROOTS, tree)
    new = "ckboo.graphs.feasibility"
    (tree["ckboo"] / "graphs").mkdir()
    (tree["ckboo"] / "graphs" / "__init__.py").write_text('"""Graph checks."""\n')
    shutil.move(module_file(old, tree), tree["ckboo"] / "graphs" / "feasibility.py")
    _rewrite(tree["ckboo"].parent, old, new)
    assert new in closure(ROOTS, tree) and old not in closure(ROOTS, tree)
    assert code_version(*ROOTS, dirs=tree) == before


def test_docstrings_comments_order_and_imports_do_not_count_but_a_body_does(tree):
    before = code_version(*ROOTS, dirs=tree)
    f = tree["solvers"] / "construct.py"
    text = f.read_text()
    end_doc = text.index('"""', 3) + 3
    first_def = text.index("\ndef ")
    head, *defs = text[first_def:].split("\ndef ")
    # another module docstring, a comment, the file's functions in reverse order
    f.write_text('"""Another docstring."""' + text[end_doc:first_def] + "\n# a comment\n"
                 + "\ndef ".join([head, *defs[::-1]]))
    assert code_version(*ROOTS, dirs=tree) == before
    f.write_text(text.replace("return", "return  ", 1))  # formatting
    assert code_version(*ROOTS, dirs=tree) == before
    # an import inside a function, and a function's docstring, do not count either
    assert statement_hashes("def f():\n    import os\n    return 1\n") == \
        statement_hashes('def f():\n    """Doc."""\n    from os import path\n    return 1\n')
    body = text[first_def:].split(":\n", 1)
    f.write_text(text[:first_def] + body[0] + ":\n    _unused = 1\n" + body[1])
    assert code_version(*ROOTS, dirs=tree) != before


def test_each_solver_keys_on_its_own_code():
    """The exact solver's code re-keys its jobs, not the heuristic's or the DQN's; the code
    every job runs is in every key; the key module and instance validation are in none."""
    import solvers  # noqa: F401

    cpsat, heur, dqn = (set(closure([m, "ckboo.runner.jobs"])) for m in ("solvers.cpsat", "solvers.heuristic",
                                                                    "solvers.dqn"))
    assert {"solvers.cpsat", "ckboo.bounds.pair_lp", "ckboo.bounds.solver_free",
            "solvers.ils"} <= cpsat
    assert "solvers.cpsat" not in heur and "ckboo.bounds.pair_lp" not in heur | dqn
    assert {"ckboo.rl.model", "ckboo.rl.env", "solvers.local_search"} <= dqn
    for shared in ("ckboo.core.objective", "ckboo.core.instance", "ckboo.runner.jobs", "solvers"):
        assert shared in cpsat and shared in heur and shared in dqn
    assert not NOT_RESULT_CODE & (cpsat | heur | dqn)

    from ckboo.runner.jobs import solver_code_version

    assert len({solver_code_version(n) for n in ("cpsat", "heuristic", "dqn")}) == 3


def test_the_modules_it_leaves_out_exist():
    """A module named as not result code must exist: a move that forgets to rename it here
    would otherwise put its code into every key unnoticed."""
    for name in NOT_RESULT_CODE:
        assert module_file(name, package_dirs()) is not None, name
