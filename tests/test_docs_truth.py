"""What the package's docstrings and comments claim is true.

* Every file a docstring or comment inside the package cites (`docs/model.md`,
  `tests/core/reference_ik.py`, `dh.toml`) exists in the repository. A name the package's own
  code writes or globs (`comparison.md`, `session-*.mcap`: a string literal in the code) is an
  output, not a citation, and is not looked up.
* The example in the package docstring runs as written.
"""

from __future__ import annotations

import ast
import fnmatch
import io
import re
import subprocess
import sys
import textwrap
import tokenize
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "server" / "cram_teleop"
EXTENSIONS = "md|py|toml|urdf|json|ya?ml|txt|html|js|css|sh|cfg|ini|mcap|png|csv|npz"
# a file name with one of those extensions, with or without directories, not part of a URL
# or of a longer dotted or slashed word
CITED = re.compile(rf"(?<![\w./:-])((?:[\w.-]+/)*[\w-][\w.-]*\.(?:{EXTENSIONS}))(?![\w/])")


def _texts(path: Path) -> tuple[list[str], set[str]]:
    """(docstrings and comments, the other string literals) of one module."""
    src = path.read_text(encoding="utf-8")
    tree = ast.parse(src)
    docs: list[str] = []
    doc_nodes: set[int] = set()
    for node in ast.walk(tree):
        # a docstring (of a module, class or function, or after an assignment): a string
        # expression statement
        value = node.value if isinstance(node, ast.Expr) else None
        if isinstance(value, ast.Constant) and isinstance(value.value, str):
            docs.append(value.value)
            doc_nodes.add(id(value))
    literals = {
        n.value
        for n in ast.walk(tree)
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in doc_nodes
    }
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            docs.append(tok.string)
    return docs, literals


MODULES = sorted(PKG.rglob("*.py"))
WRITTEN = set().union(*(_texts(p)[1] for p in MODULES))
FILE_NAMES = {p.name for p in REPO.rglob("*") if p.is_file() and ".venv" not in p.parts}


def _exists(cited: str, module: Path) -> bool:
    """Whether a cited path names a file of the repository (relative to the repository, the
    package, the citing module's folder or one above it; a bare name anywhere)."""
    if "/" not in cited:
        return cited in FILE_NAMES
    roots = [REPO, REPO / "server", PKG, PKG / "robot_description", *module.parents]
    return any((root / cited).is_file() for root in roots)


def _is_output(cited: str) -> bool:
    name = cited.rsplit("/", 1)[-1]
    return any(fnmatch.fnmatchcase(name, lit.rsplit("/", 1)[-1]) for lit in WRITTEN if "." in lit)


def citations(path: Path) -> list[str]:
    docs, _ = _texts(path)
    return [m.group(1) for text in docs for m in CITED.finditer(text)]


def test_the_scan_finds_citations_and_outputs():
    """The scanner sees what it is meant to see (else the test below passes on nothing)."""
    kernels = citations(PKG / "core" / "_kernels.py")
    assert "tests/core/reference_ik.py" in kernels
    assert _exists("tests/core/reference_ik.py", PKG / "core" / "_kernels.py")
    assert not _exists("docs/no-such-file.md", PKG / "core" / "_kernels.py")
    assert not _exists("STYLE.md", PKG / "core" / "_kernels.py")
    assert _is_output("session-20250101-120000.mcap")  # the recorder's glob
    assert not _is_output("STYLE.md")
    assert sum(len(citations(p)) for p in MODULES) > 20


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PKG)))
def test_every_file_a_docstring_or_comment_cites_exists(path):
    missing = [c for c in citations(path) if not _exists(c, path) and not _is_output(c)]
    assert not missing, f"{path.relative_to(REPO)} cites files the repository lacks: {missing}"


def test_the_package_docstring_example_runs():
    import cram_teleop

    doc = cram_teleop.__doc__
    block = doc.split("::", 1)[1]
    code = textwrap.dedent("\n".join(ln for ln in block.splitlines() if ln.startswith("    ")))
    assert "from cram_teleop import" in code
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
