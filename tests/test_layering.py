"""The stage packages stack without an upward arrow (docs/ARCHITECTURE.md), and stay small.

Every import is read from the source (module level and inside functions alike), so a lazy
import that would pull torch into the runtime, or export into the model package, fails here.
Command modules (`<package>/commands/*.py` and the CLI) are the application layer on top of the
libraries: they may import any stage, lazily, with an install hint where it is optional.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("runtime", "calibration", "viz", "poselectr", "export", "bench")
# what each stage's library modules may import, itself included
ALLOWED = {
    "runtime": {"runtime"},
    "calibration": {"runtime", "calibration"},
    "viz": {"runtime", "viz"},
    "poselectr": {"runtime", "poselectr"},
    "export": {"runtime", "poselectr", "export"},
    "bench": set(STAGES),
}
MAX_LINES = 500


def _modules(stage: str) -> list[Path]:
    return sorted((ROOT / stage).rglob("*.py"))


def _is_command(path: Path) -> bool:
    rel = path.relative_to(ROOT)
    return "commands" in rel.parts or rel == Path("poselectr/cli.py")


def imported_stages(path: Path) -> set[str]:
    """The stage packages `path` imports anywhere in its body."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        out |= {n.split(".")[0] for n in names} & set(STAGES)
    return out


@pytest.mark.parametrize("stage", STAGES)
def test_no_stage_imports_upwards(stage: str) -> None:
    bad = {str(p.relative_to(ROOT)): sorted(imported_stages(p) - ALLOWED[stage])
           for p in _modules(stage) if not _is_command(p)}
    bad = {k: v for k, v in bad.items() if v}
    assert not bad, f"upward imports (see docs/ARCHITECTURE.md): {bad}"


def test_the_checker_sees_lazy_imports(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from export.quantize import quantize_int8\n    import bench.stats\n")
    assert imported_stages(f) == {"export", "bench"}


def test_no_module_is_over_500_lines() -> None:
    long = {str(p.relative_to(ROOT)): n for stage in STAGES + ("benchmarks",)
            for p in _modules(stage) if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these by idea: {long}"
