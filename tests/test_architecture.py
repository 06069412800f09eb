"""The architecture's rule, checked on the source (AST, function-local imports included).

* The real-world core (calib, mapping, policy, execution, logs) never imports the simulator.
* Core packages import each other one way: mapping at the bottom; no package cycle; no module cycle.
* Every project import goes through the ``vbm`` namespace (a bare ``import mapping`` would load a second
  copy of the module, or another distribution's).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("calib", "mapping", "policy", "execution", "logs")
PACKAGES = (*CORE, "sim")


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
        for f in sorted((ROOT / pkg).glob("*.py")):
            name = f"vbm.{pkg}" if f.stem == "__init__" else f"vbm.{pkg}.{f.stem}"
            graph[name] = [(m, line, local, f) for m, line, local in _imports(f)]
    return graph


GRAPH = _module_graph()


def test_the_core_never_imports_the_simulator():
    hits = [
        f"{f.relative_to(ROOT)}:{line} imports {m}"
        for mod, imps in GRAPH.items()
        if mod.split(".")[1] in CORE
        for m, line, _, f in imps
        if m == "vbm.sim" or m.startswith("vbm.sim.") or m.split(".")[0] == "sim" or "pybullet" in m
    ]
    assert hits == [], "\n".join(hits)


def test_project_imports_use_the_vbm_namespace():
    files = [*(ROOT / p for p in PACKAGES), ROOT / "tests"]
    hits = []
    for d in files:
        for f in sorted(d.glob("*.py")):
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


def test_core_packages_form_no_cycle_and_mapping_is_the_bottom():
    edges: dict[str, set[str]] = {p: set() for p in PACKAGES}
    for mod, imps in GRAPH.items():
        src = mod.split(".")[1]
        for m, *_ in imps:
            parts = m.split(".")
            if parts[0] == "vbm" and len(parts) > 1 and parts[1] in PACKAGES and parts[1] != src:
                edges[src].add(parts[1])
    core = {p: edges[p] & set(CORE) for p in CORE}
    assert _cycle(core) is None, f"package cycle: {' -> '.join(_cycle(core))}"
    assert core["mapping"] == set(), f"mapping must be the bottom, imports {core['mapping']}"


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
    budget = {"calib": 0, "mapping": 0, "policy": 10, "execution": 1, "logs": 0}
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
        "import vbm.execution.run_cli, vbm.execution.loop, vbm.logs.replay, vbm.policy.registry, vbm.calib.cli\n"
        "from vbm.mapping.orthomap import OrthoMap\n"
        "from vbm.policy.plan import Policy\n"
        "m = np.load('tests/data/ortho_seed0.npz')\n"
        "om = OrthoMap(m['rgb'], m['height'], m['known'])\n"
        "for sel in ('gnn', 'hybrid'):\n"
        "    assert Policy(selector=sel).plan(om, tuple(m['robot_pose'])).pose is not None\n"
        "bad = [n for n in sys.modules if n.startswith('vbm.sim') or n in ('pybullet', 'e2cnn') or n in\n"
        "       ('vbm.policy.train', 'vbm.policy.stage2_train', 'vbm.policy.data', 'vbm.policy.equivariant')]\n"
        "assert not bad, bad\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
