"""The package layers, read from the source: no module imports from a layer above its own,
and no two modules import each other (directly or round a longer circle)."""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
from importlib.metadata import distribution
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("labkit", "calib", "chinet", "eval")
# Bottom to top (DEVELOPERS.md, "Shape"); a module belongs to the longest prefix listed.
LAYERS = [
    ("labkit.core", "labkit"),
    ("labkit.render",),
    ("calib",),
    ("labkit.mocap", "labkit.capture"),
    ("labkit.sim",),
    ("labkit.imaging", "labkit.export"),
    ("chinet",),
    ("eval",),
    ("labkit.apps", "labkit.__main__"),
]


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


def layer(module: str) -> int:
    best, rank = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    assert rank is not None, f"{module}: in no layer"
    return rank


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """Project modules that ``name`` imports anywhere in its source (deferred imports in
    functions included)."""
    tree = ast.parse(path.read_text(), str(path))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[:len(pkg.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            # `from pkg import mod` imports the module pkg.mod; `from pkg import name`, pkg.
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


@functools.cache
def graph() -> dict[str, set[str]]:
    """Each project module's project imports (read when a test first asks, not at
    collection)."""
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def test_every_module_has_a_layer():
    for name in graph():
        layer(name)


def test_no_module_imports_from_a_layer_above():
    upward = [f"{a} ({LAYERS[layer(a)][0]}) imports {b} ({LAYERS[layer(b)][0]})"
              for a, deps in graph().items() for b in deps if layer(b) > layer(a)]
    assert not upward, "\n".join(upward)


def test_no_import_circles():
    edges = graph()
    state: dict[str, int] = {}
    circles = []

    def visit(node, trail):
        state[node] = 1
        for dep in sorted(edges[node]):
            if state.get(dep) == 1:
                circles.append(" -> ".join([*trail[trail.index(dep):], dep]))
            elif dep not in state:
                visit(dep, [*trail, dep])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not circles, "\n".join(circles)


def test_the_checker_sees_an_upward_and_a_circular_import(tmp_path):
    """The checks can fail: a core module importing the apps, and two modules importing
    each other, are both found."""
    known = {"labkit.core.a": tmp_path / "a.py", "labkit.apps.cli": tmp_path / "cli.py",
             "labkit.core.b": tmp_path / "b.py"}
    known["labkit.core.a"].write_text("def f():\n    from labkit.apps.cli import main\n"
                                      "from labkit.core import b\n")
    known["labkit.core.b"].write_text("from . import a\n")
    known["labkit.apps.cli"].write_text("")
    deps = {n: imports(n, p, known) for n, p in known.items()}
    assert deps["labkit.core.a"] == {"labkit.apps.cli", "labkit.core.b"}
    assert deps["labkit.core.b"] == {"labkit.core.a"}
    assert layer("labkit.apps.cli") > layer("labkit.core.a")


def _loaded_by(*statements: str) -> list[set[str]]:
    """The modules loaded after each statement, run in turn in one fresh interpreter."""
    code = "import sys\n" + "".join(f"{st}\nprint('\\n'.join(sys.modules))\nprint('--')\n"
                                    for st in statements)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    return [set(part.split()) for part in out.stdout.split("--\n")[:-1]]


@pytest.mark.integration
def test_describing_a_scene_loads_no_renderer():
    """The simulator's physics, the scene types, motion capture and calibration import no
    GL backend (one interpreter for all: a module that pulls it in fails the test)."""
    (loaded,) = _loaded_by("import labkit.sim, labkit.sim.motion, labkit.render.scene, "
                           "labkit.mocap, calib.pipeline")
    assert "pyrender" not in loaded and "labkit.render.renderer" not in loaded


def test_help_loads_no_heavy_library():
    """Each command's --help (pyproject's entry points) answers without torch, trimesh,
    scipy or the renderer: the commands import them once their arguments are parsed.  One
    interpreter answers them in turn; a heavy module is charged to the first that loads it."""
    entries = sorted(distribution("chinet-lab").entry_points.select(group="console_scripts"),
                     key=lambda e: e.name)
    assert len(entries) >= 5
    loaded = _loaded_by(*(
        "import contextlib, io\n"
        f"from {e.module} import {e.attr}\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
        f"    {e.attr}(['--help'])" for e in entries))
    heavy = [(e.name, {m.split(".")[0] for m in mods - before} & {"torch", "trimesh", "scipy",
                                                                  "pyrender", "matplotlib"})
             for e, before, mods in zip(entries, [set(), *loaded[:-1]], loaded, strict=True)]
    assert not [h for h in heavy if h[1]], heavy


def test_chinet_train_refuses_its_arguments_mistakes_before_torch():
    """A repeated seed, a repeated sequence or a --set without a value: refused (exit 2)
    before torch is imported, so at once."""
    statements = [
        "import contextlib, io\n"
        "from chinet.cli import train_main\n"
        "with contextlib.redirect_stderr(io.StringIO()):\n"
        f"    assert train_main(['--data', '.', '--out', 'x', {extra}]) == 2"
        for extra in ("'--seeds', '0,1,0'", "'--train', '00,00'", "'--set', 'stage1.epochs'")]
    for mods in _loaded_by(*statements):
        assert "torch" not in mods


@pytest.mark.integration
def test_inference_loads_nothing_of_training():
    """chinet.predict needs the model and its checkpoint, not the trainer, the augmentation
    or the stages; tqdm and torch.distributed come with torch itself (torch.hub imports
    tqdm), so they are compared against a plain `import torch` first in the same
    interpreter."""
    plain, loaded = _loaded_by("import torch, numpy, cv2", "import chinet.predict")
    assert not loaded & {"chinet.train", "chinet.stages", "chinet.augment", "chinet.runlog"}
    extra = loaded - plain
    assert not {m for m in extra if m.split(".")[0] == "tqdm" or
                m.startswith("torch.distributed")}
