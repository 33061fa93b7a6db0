"""The package layout by role: no import cycles between modules (function-level imports
included), and the public names and `python -m` entry points keep working."""

import ast
import importlib.util
import os

import asymloc_jax

ROOT = os.path.dirname(asymloc_jax.__file__)


def _modules():
    out = {}
    for folder, _, files in os.walk(ROOT):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), os.path.dirname(ROOT))
                name = rel[:-3].replace(os.sep, ".")
                out[name.removesuffix(".__init__")] = os.path.join(folder, f)
    return out


def _imports(path, modules):
    """asymloc_jax modules that the file imports anywhere (top level or in functions)."""
    deps = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.startswith("asymloc_jax"):
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                deps.add(sub if sub in modules else node.module)
        elif isinstance(node, ast.Import):
            deps |= {a.name for a in node.names if a.name.startswith("asymloc_jax.")}
    return deps


def test_no_import_cycles():
    modules = _modules()
    graph = {m: {d for d in _imports(p, modules) if d in modules and d != m}
             for m, p in modules.items()}
    # the top-level package only forwards (lazily) to deploy/ and the core; leave it out
    graph = {m: d - {"asymloc_jax"} for m, d in graph.items() if m != "asymloc_jax"}
    state, cycles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(graph.get(m, ())):
            if state.get(d) == "open":
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, f"import cycles: {cycles}"
    # the known cycle of the flat layout (api -> models -> shipped -> api) stays broken
    assert "asymloc_jax.models.extractor" not in graph["asymloc_jax.models.shipped"]


def test_public_names_and_entry_points():
    import asymloc_jax.baselines
    import asymloc_jax.losses

    assert callable(asymloc_jax.load_extractor) and callable(asymloc_jax.match_mnn)
    assert callable(asymloc_jax.to_cv2)
    assert callable(asymloc_jax.losses.asymloc_loss)
    assert callable(asymloc_jax.losses.mutual_matching_matrix)
    assert callable(asymloc_jax.baselines.silk_loss)
    for cli in ("train", "sweep", "evaluate", "report", "extract", "match", "export",
                "models"):
        spec = importlib.util.find_spec(f"asymloc_jax.{cli}")
        assert spec is not None, cli
        if spec.submodule_search_locations:  # a package: `python -m` needs __main__
            assert importlib.util.find_spec(f"asymloc_jax.{cli}.__main__") is not None
