"""The code and docs cite documents that ship with the repository, never the SPEC file that does not."""

import re

from tests.conftest import REPO_ROOT

# "SPEC" as a citation, not the solver modules' ``SPEC = SolverSpec(...)`` or ``lognn.SPEC``.
CITATION = re.compile(r"(?<![.\w`])SPEC\b(?! =)")
SHIPPED = ["service", "clients", "model_store", "tests", "docs"]


def test_no_file_cites_the_spec():
    files = [path for folder in SHIPPED for path in (REPO_ROOT / folder).rglob("*") if path.suffix in (".py", ".md")]
    files += [REPO_ROOT / "README.md", REPO_ROOT / "Dockerfile", REPO_ROOT / "Makefile"]
    citing = [
        f"{path.relative_to(REPO_ROOT)}:{number}"
        for path in files
        if path != REPO_ROOT / "tests" / "docs" / "test_references.py"
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1)
        if CITATION.search(line)
    ]
    assert len(files) > 50 and citing == []
