"""Import contracts: no layer imports upward (the layer diagram in mardpg_core/__init__.py).

Every module of the six packages is parsed with :mod:`ast`; every ``import`` counts, also the
lazy ones inside functions (a lazy upward import is still an upward dependency). Checked:

- the project packages each layer may import (:data:`MAY_IMPORT`);
- the third-party packages the two onboard layers import at module level: ``mardpg_core``
  numpy only, ``deploy`` numpy, onnxruntime, pymavlink and pyserial (optional extras must
  sit behind a lazy import inside a function).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mardpg_core", "mardpg_sim", "deploy", "mardpg_train", "hil", "mardpg_nav")
MAY_IMPORT: dict[str, set[str]] = {
    "mardpg_core": set(),
    "mardpg_sim": {"mardpg_core"},
    "deploy": {"mardpg_core"},
    "mardpg_train": {"mardpg_core", "mardpg_sim"},
    "hil": {"mardpg_core", "mardpg_sim", "deploy"},
    "mardpg_nav": set(PACKAGES) - {"mardpg_nav"},  # the CLI wires every layer; nothing imports it
}
THIRD_PARTY_TOP_LEVEL: dict[str, set[str]] = {
    "mardpg_core": {"numpy"},
    "deploy": {"numpy", "onnxruntime", "pymavlink", "serial"},
}
# Modules that are an optional extra themselves: imported only lazily (inside a function) by the
# rest of their layer, so their own module-level imports of the extra are allowed.
EXTRA_MODULES: dict[str, set[str]] = {
    "deploy.ros2_msgs": {
        "cyclonedds"
    },  # the ROS 2 message types; deploy.dds imports it on first use
}
# The hil -> CLI cycle: the lock-step runtime reuses `mardpg fly`'s argument parser. It goes
# with the Runtime split (an injected clock instead of a subclass); until then this one
# import is expected and nothing else may join it.
KNOWN_CYCLE = {("hil.lockstep_runtime", "mardpg_nav.commands")}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path) -> list[tuple[str, int, bool]]:
    """``(imported module, line, lazy)`` for every import in the file; relative ones resolved."""
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    lazy_nodes = {
        id(n)
        for f in ast.walk(tree)
        if isinstance(f, ast.FunctionDef | ast.AsyncFunctionDef)
        for n in ast.walk(f)
    }
    out = []
    for node in ast.walk(tree):
        lazy = id(node) in lazy_nodes
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, lazy) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod != "__future__":
                out.append((mod, node.lineno, lazy))
    return out


def violations(root: Path = ROOT) -> tuple[list[str], set[tuple[str, str]]]:
    """(one line per broken rule, the (importer, imported) pairs of upward project imports);
    the pairs in ``KNOWN_CYCLE`` are left out of the lines."""
    bad, upward = [], set()
    stdlib = set(sys.stdlib_module_names)
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            me = module_name(path, root)
            for mod, line, lazy in imports_of(path, root):
                top = mod.split(".")[0]
                where = f"{path.relative_to(root)}:{line}"
                if top in PACKAGES:
                    if top != pkg and top not in MAY_IMPORT[pkg]:
                        upward.add((me, mod))
                        if (me, mod) not in KNOWN_CYCLE:
                            bad.append(f"{where}: {pkg} imports {mod} (a layer above it)")
                elif pkg in THIRD_PARTY_TOP_LEVEL and not lazy and top not in stdlib:
                    if top not in THIRD_PARTY_TOP_LEVEL[pkg] | EXTRA_MODULES.get(me, set()):
                        bad.append(f"{where}: {pkg} imports {mod} at module level")
    return bad, upward


def test_no_layer_imports_upward():
    bad, upward = violations()
    assert not bad, "\n".join(bad)
    if upward & KNOWN_CYCLE:
        pytest.xfail(
            "hil/lockstep_runtime.py still imports mardpg_nav.commands.fly (the hil -> CLI "
            "cycle, removed with the Runtime split); every other contract holds"
        )


def test_the_contract_check_fails_on_a_planted_upward_import(tmp_path):
    """The check is not vacuous: a tree with one upward import per kind is caught line by line."""
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "deploy" / "bad.py").write_text("import numpy\nfrom mardpg_sim.core import X\n")
    (tmp_path / "mardpg_core" / "bad.py").write_text("def f():\n    from ..deploy import y\n")
    (tmp_path / "mardpg_sim" / "bad.py").write_text(
        "from mardpg_core.spec import Spec\nimport mardpg_train.learner\n"
    )
    (tmp_path / "hil" / "bad.py").write_text("import torch\nfrom mardpg_nav.cli import main\n")
    (tmp_path / "deploy" / "extra.py").write_text("import torch\ndef f():\n    import cyclonedds\n")
    bad, upward = violations(tmp_path)
    assert sorted(bad) == [
        "deploy/bad.py:2: deploy imports mardpg_sim.core (a layer above it)",
        "deploy/extra.py:1: deploy imports torch at module level",
        "hil/bad.py:2: hil imports mardpg_nav.cli (a layer above it)",
        "mardpg_core/bad.py:2: mardpg_core imports deploy (a layer above it)",
        "mardpg_sim/bad.py:2: mardpg_sim imports mardpg_train.learner (a layer above it)",
    ]
    assert ("hil.bad", "mardpg_nav.cli") in upward


@pytest.mark.integration
def test_the_onboard_layers_import_without_torch_or_pybullet():
    """What the aircraft installs (mardpg_core, deploy) runs without the training stack."""
    import subprocess

    code = (
        "import sys, mardpg_core.planner, mardpg_core.frames, deploy.planner, deploy.policy;"
        "print(sorted(m for m in ('torch', 'pybullet', 'mardpg_sim', 'mardpg_train') "
        "if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip() == "[]"
