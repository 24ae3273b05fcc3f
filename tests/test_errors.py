"""One error base for the runtime: every error class is defined in `runtime.errors` and is a
`RunError` (the time limit's BaseException aside), so ``kprc run`` catches one type."""

from __future__ import annotations

import ast
import inspect

from conftest import ROOT
import runtime.errors as errors


def test_every_runtime_error_class_lives_in_runtime_errors():
    elsewhere = []
    for path in (ROOT / "runtime").rglob("*.py"):
        if path.name == "errors.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef) and any(
                    isinstance(b, ast.Name) and (b.id.endswith(("Error", "Exception")) or b.id == "BaseException")
                    for b in node.bases):
                elsewhere.append(f"{path.relative_to(ROOT)} {node.name}")
    assert elsewhere == ["runtime/exec/usercode.py CallTimeout"], elsewhere


def test_every_error_is_a_run_error_and_keeps_what_it_was():
    classes = [c for _, c in inspect.getmembers(errors, inspect.isclass) if c.__module__ == "runtime.errors"]
    assert len(classes) == len(errors.__all__) >= 10
    assert all(issubclass(c, errors.RunError) for c in classes)
    assert issubclass(errors.CheckpointError, ValueError) and issubclass(errors.DamagedArtifactError, ValueError)
    assert issubclass(errors.UnknownPolicyError, LookupError)
