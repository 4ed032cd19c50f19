"""protocol stands alone: numpy + msgpack + stdlib, no other package of ours, no side effects."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import protocol

PACKAGE = Path(protocol.__file__).parent
ALLOWED_THIRD_PARTY = {"numpy", "msgpack"}


def test_protocol_imports_only_numpy_msgpack_and_the_stdlib() -> None:
    for path in sorted(PACKAGE.glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                roots = [alias.name.split(".")[0] for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                roots = [(node.module or "").split(".")[0]]
            else:
                continue
            for root in roots:
                assert root in ALLOWED_THIRD_PARTY or root in sys.stdlib_module_names, (
                    f"{path.name} imports {root}"
                )


def test_importing_protocol_loads_no_heavy_or_sibling_packages() -> None:
    code = (
        "import sys, protocol, protocol.examples\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'torch', 'zenoh', 'gtsam', 'open3d', 'pinnet', 'agents', 'mapserver', 'hypothesis'})\n"
        "print(bad)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=PACKAGE.parent
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
