"""The architecture's rule, checked on the source (AST, function-local imports included).

* The real-world core (common, mapping, calib, policy, logs, execution) never imports the simulator or the
  training package; training never imports the simulator.
* Packages import each other one way, by layer (:data:`LAYERS`): a package imports only packages of lower
  layers; ``common`` imports no other package. No module cycle.
* Every project import goes through the ``vbm`` namespace (a bare ``import mapping`` would load a second
  copy of the module, or another distribution's).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# the layer of each package: a package may import packages of lower layers only (same layer: siblings)
LAYERS = {
    "common": 0,  # the bottom: workspace grid, geometry, config tree, registry, key layout, wire formats, CLI
    "mapping": 1,  # RGB-D views -> voxel map -> OrthoMap
    "calib": 2,  # the rig's extrinsics (builds on the camera path's views and fusion)
    "policy": 2,  # inference: OrthoMap + robot pose -> base pose
    "logs": 3,  # recordings and replay (re-maps, re-plans)
    "execution": 4,  # the live loop, zenoh, cameras on the network
    "train": 5,  # training on the core
    "sim": 6,  # the test bench on the core (and the training it drives)
}
CORE = ("common", "mapping", "calib", "policy", "logs", "execution")
PACKAGES = tuple(LAYERS)


def _imports(path: Path):
    """(module name, line, function-local?) of every absolute import in a file."""
    tree = ast.parse(path.read_text(), str(path))
    out = []

    def visit(node, local):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, local) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                out.append((child.module, child.lineno, local))
            visit(child, local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(tree, False)
    return out


def _module_graph():
    """{vbm.pkg.module: {(imported vbm module, line, local)}} over the project's packages."""
    graph = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT / pkg).with_suffix("").parts
            name = ".".join(("vbm", pkg, *(parts[:-1] if parts[-1] == "__init__" else parts)))
            graph[name] = [(m, line, local, f) for m, line, local in _imports(f)]
    return graph


GRAPH = _module_graph()


def _forbidden(graph, packages, targets, libs=()):
    """Imports from ``packages`` of a package in ``targets`` (or of a library in ``libs``), as lines."""
    return [
        f"{f.relative_to(ROOT)}:{line} imports {m}"
        for mod, imps in graph.items()
        if mod.split(".")[1] in packages
        for m, line, _, f in imps
        if m.split(".")[:2] in ([["vbm", t] for t in targets]) or m.split(".")[0] in (*targets, *libs)
    ]


def test_the_core_never_imports_the_simulator_or_training():
    hits = _forbidden(GRAPH, CORE, ("sim", "train"), ("pybullet", "e2cnn"))
    assert hits == [], "\n".join(hits)


def test_training_never_imports_the_simulator():
    hits = _forbidden(GRAPH, ("train",), ("sim",), ("pybullet",))
    assert hits == [], "\n".join(hits)


def test_project_imports_use_the_vbm_namespace():
    files = [*(ROOT / p for p in PACKAGES), ROOT / "tests"]
    hits = []
    for d in files:
        for f in sorted(d.rglob("*.py")):
            hits += [
                f"{f.relative_to(ROOT)}:{line} imports {m}" for m, line, _ in _imports(f) if m.split(".")[0] in PACKAGES
            ]
    assert hits == [], "\n".join(hits)


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state and (c := dfs(m)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(edges):
        if n not in state and (c := dfs(n)):
            return c
    return None


def _cross_package(graph):
    """(importing package, imported package, module, line, file) of every import between two packages."""
    for mod, imps in graph.items():
        src = mod.split(".")[1]
        for m, line, _, f in imps:
            parts = m.split(".")
            if parts[0] == "vbm" and len(parts) > 1 and parts[1] in LAYERS and parts[1] != src:
                yield src, parts[1], m, line, f


def _layer_violations(graph) -> list[str]:
    """Imports of a package from one of the same or a higher layer, as lines."""
    return [
        f"{f.relative_to(ROOT)}:{line} ({src}, layer {LAYERS[src]}) imports {m}"
        for src, dst, m, line, f in _cross_package(graph)
        if LAYERS[dst] >= LAYERS[src]
    ]


def test_packages_import_only_lower_layers():
    hits = _layer_violations(GRAPH)
    assert hits == [], "\n".join(hits)


def test_the_layer_check_fails_on_a_violation():
    """The checks above can fail: an upward import (mapping -> policy) and a core import of the simulator are
    both reported."""
    fake = ROOT / "mapping" / "fake.py"
    graph = {"vbm.mapping.fake": [("vbm.policy.plan", 3, True, fake), ("vbm.sim.world.oracle", 4, False, fake)]}
    assert len(_layer_violations(graph)) == 2
    assert len(_forbidden(graph, CORE, ("sim", "train"))) == 1


def test_the_package_order():
    """Every package is in a layer, and the layers are what the README's Architecture section draws."""
    assert set(PACKAGES) == {p.name for p in ROOT.iterdir() if (p / "__init__.py").exists() and p.name != "tests"}
    text = (ROOT / "README.md").read_text()
    assert "common  <──  mapping  <──  calib, policy  <──  logs  <──  execution" in text


def test_no_module_cycle_even_through_function_local_imports():
    edges = {
        mod: {m for m, *_ in imps if m in GRAPH and m != mod and not m.endswith("__init__")}
        for mod, imps in GRAPH.items()
    }
    cyc = _cycle(edges)
    assert cyc is None, f"module cycle: {' -> '.join(cyc)}"


@pytest.mark.parametrize("pkg", CORE)
def test_function_local_project_imports_only_defer_heavy_dependencies(pkg):
    """Outside the command modules (``cli.py``, ``*_cli.py``: they import late so that ``--help`` is fast),
    function-local project imports are for modules that pull torch, e2cnn or rosbags. A budget per package
    that may only shrink."""
    budget = {"common": 0, "calib": 0, "mapping": 0, "policy": 10, "execution": 1, "logs": 0}
    local = [
        f"{f.relative_to(ROOT)}:{line} {m}"
        for mod, imps in GRAPH.items()
        if mod.split(".")[1] == pkg
        for m, line, is_local, f in imps
        if is_local and m.startswith("vbm.") and not (f.stem == "cli" or f.stem.endswith("_cli"))
    ]
    assert len(local) <= budget[pkg], "\n".join(local)


def test_inference_and_the_live_loop_load_no_training_or_simulator_code():
    """Planning with the shipped policy, and importing the live loop, the replay and the registry, load neither
    the simulator nor the training code (stage-1 training, REINFORCE, data loaders, e2cnn)."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "import vbm.execution.run_cli, vbm.execution.loop, vbm.logs.replay, vbm.common.registry, vbm.calib.cli\n"
        "from vbm.mapping.orthomap import OrthoMap\n"
        "from vbm.policy.plan import Policy\n"
        "m = np.load('tests/data/ortho_seed0.npz')\n"
        "om = OrthoMap(m['rgb'], m['height'], m['known'])\n"
        "for sel in ('gnn', 'hybrid'):\n"
        "    assert Policy(selector=sel).plan(om, tuple(m['robot_pose'])).chosen is not None\n"
        "bad = [n for n in sys.modules if n.split('.')[:2] in (['vbm', 'sim'], ['vbm', 'train'])\n"
        "       or n.split('.')[0] in ('pybullet', 'e2cnn')]\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]


def _core_functions():
    """(lines, 'file:function') of every function in the core."""
    rows = []
    for pkg in CORE:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            tree = ast.parse(f.read_text(), str(f))
            rows += [
                (n.end_lineno - n.lineno + 1, f"{f.relative_to(ROOT)}:{n.name}")
                for n in ast.walk(tree)
                if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
            ]
    return sorted(rows, reverse=True)


def test_no_core_function_is_over_80_lines():
    long = [f"{w} ({n} lines)" for n, w in _core_functions() if n > 80]
    assert long == [], "split into named steps: " + "; ".join(long)


def test_the_report_make_arch_prints():
    text = report()
    assert "0: common    -> -" in text and "layer violations: 0" in text and "longest core functions:" in text


def report() -> str:
    """What ``make arch`` prints: the package order with the imports that realise it, the longest core
    functions, and the function-local project imports outside command modules."""
    edges: dict[str, set[str]] = {p: set() for p in PACKAGES}
    for src, dst, *_ in _cross_package(GRAPH):
        edges[src].add(dst)
    local = [
        f"  {f.relative_to(ROOT)}:{line} {m}"
        for mod, imps in GRAPH.items()
        if mod.split(".")[1] in CORE
        for m, line, is_local, f in imps
        if is_local and m.startswith("vbm.") and not (f.stem == "cli" or f.stem.endswith("_cli"))
    ]
    out = ["package order (layer: package -> the packages it imports):"]
    out += [f"  {LAYERS[p]}: {p:9s} -> {', '.join(sorted(edges[p], key=LAYERS.get)) or '-'}" for p in PACKAGES]
    out.append("longest core functions:")
    out += [f"  {n:4d} lines  {w}" for n, w in _core_functions()[:5]]
    out.append(f"function-local project imports outside command modules (core): {len(local)}")
    out += local
    out.append(f"layer violations: {len(_layer_violations(GRAPH))}")
    return "\n".join(out)


if __name__ == "__main__":
    print(report())
