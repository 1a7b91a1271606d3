"""The layout is the architecture: roles talk only through ``protocol`` (the contract)
and may use ``deploy.runtime`` (configuration, sessions); ``protocol`` imports no
transport, log or plotting library and no other zenav package. Every module's imports
are read with ``ast``, including those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROLES = ("actors", "learner", "depth_service", "recorder")
PACKAGES = (*ROLES, "protocol", "deploy")
PROTOCOL_FORBIDDEN = ("zenoh", "mcap", "matplotlib", "torch", "pybullet", "deploy", *ROLES)
RUNTIME = "deploy.runtime"


def imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def violations(package: str, allowed: callable) -> list[str]:
    return [f"{p.relative_to(ROOT)}:{line}: imports {mod}"
            for p in modules(package) for line, mod in imports(p) if not allowed(mod)]


@pytest.mark.parametrize("role", ROLES)
def test_no_role_imports_another_role_or_the_launcher(role):
    def allowed(mod: str) -> bool:
        top = mod.split(".")[0]
        if top in ROLES:
            return top == role
        return top != "deploy" or mod == RUNTIME or mod.startswith(RUNTIME + ".")
    assert violations(role, allowed) == []


def test_protocol_is_only_the_contract():
    def allowed(mod: str) -> bool:
        return mod.split(".")[0] not in PROTOCOL_FORBIDDEN
    assert violations("protocol", allowed) == []


def test_the_runtime_depends_only_on_the_contract():
    def allowed(mod: str) -> bool:
        top = mod.split(".")[0]
        return top not in ROLES and (top != "deploy" or mod.startswith(RUNTIME))
    assert [v for v in violations("deploy", allowed) if "/runtime/" in v] == []


def test_every_package_has_modules_to_check():
    """Guards the test itself: a renamed folder would otherwise pass vacuously."""
    for package in PACKAGES:
        assert len(modules(package)) >= 2, package


def test_the_checker_catches_a_role_to_role_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from learner.replay import ReplayBuffer\n")
    assert imports(bad) == [(2, "learner.replay")]
