"""The house rules: one `fluxtrack` namespace, one direction of imports, no import cycles, and a
wheel that works from a fresh virtual environment outside the checkout.

The import graph is read from the source as text (every `import`, function-level ones included),
with the folders mapped to their package names as pyproject.toml's `package-dir` maps them.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PACKAGE_DIR: dict[str, str] = PYPROJECT["tool"]["setuptools"]["package-dir"]

# Lowest first. A module may import its own layer and the layers below it; the names in one
# tuple are siblings that never import each other (the estimators never see the simulator).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("fluxtrack.core",),
    ("fluxtrack.dbc",),
    ("fluxtrack.estimators", "fluxtrack.sim_ecu"),
    ("fluxtrack.runtime",),
    ("fluxtrack.tools",),
    ("fluxtrack.cli",),
    ("fluxtrack.__main__",),
)


def _modules() -> dict[str, Path]:
    """Every module of the project by its import name (`fluxtrack.…`)."""
    out: dict[str, Path] = {}
    for pkg, folder in PACKAGE_DIR.items():
        base = ROOT / folder
        for p in base.rglob("*.py"):
            rel = p.relative_to(base).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            name = ".".join([pkg, *parts])
            # a folder mapped on its own (fluxtrack.dbc) is not also a part of its parent's folder
            if any(name.startswith(other + ".") or name == other for other in PACKAGE_DIR
                   if other != pkg and other.startswith(pkg + ".") and (ROOT / PACKAGE_DIR[other]) != base):
                continue
            out[name] = p
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(name: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            r = _resolve(t)
            if r is not None and r != name:
                out.add(r)
    return out


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _layer(module: str) -> tuple[int, str] | None:
    for i, names in enumerate(LAYERS):
        for n in names:
            if module == n or module.startswith(n + "."):
                return i, n
    return None


def test_every_module_is_in_a_room():
    homeless = sorted(m for m in MODULES if _layer(m) is None and m != "fluxtrack")
    assert not homeless, f"modules outside every layer: {homeless}"


def test_imports_go_one_way():
    wrong = []
    for m, deps in GRAPH.items():
        lm = _layer(m)
        if lm is None:
            continue
        for d in deps:
            ld = _layer(d)
            if ld is None:
                continue
            if ld[0] > lm[0] or (ld[0] == lm[0] and ld[1] != lm[1]):
                wrong.append(f"{m} -> {d}")
    assert not wrong, "imports against the layering:\n" + "\n".join(sorted(wrong))


def test_the_graph_sees_lazy_imports():
    # the checks above would pass on an empty graph: make sure function-level imports are in it
    assert "fluxtrack.sim_ecu.drive" in GRAPH["fluxtrack.tools.closed_loop"]
    assert "fluxtrack.estimators.base" in GRAPH["fluxtrack.runtime.pipeline"]
    assert len(MODULES) > 60


def _cycles() -> list[list[str]]:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]
    sys.setrecursionlimit(10_000)

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    # a package whose __init__ imports its own submodules (the estimator registry) is no cycle
    return [c for c in out if not all(x.startswith(min(c, key=len)) for x in c)]


def test_no_import_cycles():
    assert _cycles() == []


def test_a_cycle_would_be_found():
    # schema imports errors and nothing else of ours: the one added arrow back closes a cycle of two
    GRAPH["fluxtrack.core.errors"].add("fluxtrack.core.schema")
    try:
        assert ["fluxtrack.core.errors", "fluxtrack.core.schema"] in _cycles()
    finally:
        GRAPH["fluxtrack.core.errors"].discard("fluxtrack.core.schema")


# ------------------------------------------------------------------------------ the wheel

@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of the files git tracks (what a clean clone has; the build's
    scratch folders stay out of the checkout)."""
    out = tmp_path_factory.mktemp("wheel")
    src = tmp_path_factory.mktemp("src")
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for f in files:
        if f.split("/", 1)[0] in (*PACKAGE_DIR.values(), "pyproject.toml", "README.md") and (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(out), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = out.glob("fluxtrack-*.whl")
    return whl


def test_the_wheel_installs_one_namespace(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert tops == {"fluxtrack", next(t for t in tops if t.endswith(".dist-info"))}, tops
    for data in ("fluxtrack/dbc/fluxtrack.dbc", "fluxtrack/dbc/fluxtrack_fd.dbc", "fluxtrack/fluxtrack.toml",
                 "fluxtrack/sim_ecu/scenarios/im-load-step.toml", "fluxtrack/sim_ecu/machines/im-paper.toml",
                 "fluxtrack/runtime/publish/json_schema.md"):
        assert data in names
    # every package of the source tree is in the wheel
    for m, p in MODULES.items():
        assert ("/".join(m.split(".")) + ("/__init__.py" if p.name == "__init__.py" else ".py")) in names, m


def test_the_wheel_works_from_a_fresh_venv(wheel, tmp_path):
    """The wheel installed by pip into a new venv, run from a folder outside the checkout. Its
    dependencies come from this test environment through a path entry (the editable install
    stays out: a .pth file inside a path entry is not processed), so this checks the wheel's own
    content and entry point without downloading numba and friends again."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300, capture_output=True)
    py = venv / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-compile",
                        "--disable-pip-version-check", str(wheel)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "zz_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    r = subprocess.run([str(venv / "bin" / "fluxtrack"), "--version"], cwd=work, capture_output=True, text=True,
                       timeout=120, env=env)
    assert r.returncode == 0 and r.stdout.startswith("fluxtrack "), r.stdout + r.stderr
    code = """
import fluxtrack, fluxtrack.dbc, fluxtrack.sim_ecu
from pathlib import Path
from fluxtrack.dbc.codec import Codec
from fluxtrack.sim_ecu.scenario import load_scenario, scenario_names
from fluxtrack.runtime.config import load_config
site = Path(fluxtrack.__file__).parent
assert Path(fluxtrack.dbc.__file__).parent == site / "dbc", fluxtrack.dbc.__file__
assert "EST_STATE" in Codec.load(0).names
names = scenario_names()
assert len(names) >= 6, names
for n in names:
    load_scenario(n)
cfg = load_config()
print(site, len(names), cfg.drives[0].spec.params.type)
"""
    r = subprocess.run([str(py), "-c", code], cwd=work, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    where, n, machine = r.stdout.split()
    assert Path(where).is_relative_to(site) and not Path(where).is_relative_to(ROOT)
    assert machine == "induction"
