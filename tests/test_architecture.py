"""The layering rules of docs/extending.md, read from the source's imports: physics
never imports the engine; the engine never imports the studies, the CLI or the
plots; nothing imports the CLI; no module imports another's underscore names; and
nothing outside the engine imports an engine name that ``nesjax.engine`` does not
export."""

import ast
import pathlib

import nesjax
import nesjax.engine

ROOT = pathlib.Path(__file__).resolve().parents[1] / "nesjax"
STUDIES = ("nesjax.maps", "nesjax.design", "nesjax.fep", "nesjax.frc", "nesjax.cli", "nesjax.plots",
           "nesjax.simulate", "nesjax.reproduce", "nesjax.params", "nesjax.model", "nesjax.linear")  # fmt: skip


def _module(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports():
    """(importing module, imported module, imported names or None) for every import,
    at any depth (lazy imports inside functions count)."""
    for path in sorted(ROOT.rglob("*.py")):
        here = _module(path)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    yield here, alias.name, None
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                yield here, node.module, [a.name for a in node.names]


IMPORTS = list(_imports())


def _under(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_the_source_is_read():
    assert len(IMPORTS) > 100 and any(m == "nesjax.engine.solve" for m, _, _ in IMPORTS)


def test_physics_never_imports_the_engine_or_the_studies():
    bad = [(m, t) for m, t, _ in IMPORTS if _under(m, "nesjax.physics")
           and (_under(t, "nesjax.engine") or any(_under(t, s) for s in STUDIES))]  # fmt: skip
    assert not bad


def test_the_engine_never_imports_studies_cli_or_plots():
    bad = [(m, t) for m, t, _ in IMPORTS if _under(m, "nesjax.engine") and any(_under(t, s) for s in STUDIES)]
    assert not bad


def test_the_studies_never_import_each_other_or_a_face():
    """maps, design, fep and frc are siblings on the engine: none imports another, nor
    simulate, the CLI or reproduce (what they share lives below: the input check in
    physics, the controller options in the engine, the atomic writers in io)."""
    studies = ("nesjax.maps", "nesjax.design", "nesjax.fep", "nesjax.frc")
    faces = ("nesjax.simulate", "nesjax.cli", "nesjax.reproduce")
    bad = [(m, t) for m, t, _ in IMPORTS for s in studies if _under(m, s)
           and (any(_under(t, o) for o in studies if o != s) or any(_under(t, f) for f in faces))]  # fmt: skip
    assert not bad


def test_nothing_imports_the_cli():
    bad = [(m, t) for m, t, _ in IMPORTS if _under(t, "nesjax.cli") and m != "nesjax.__main__" and not _under(m, "nesjax.cli")]
    assert not bad


def test_no_module_imports_another_modules_underscore_names():
    bad = [(m, t, n) for m, t, names in IMPORTS if t.startswith("nesjax") and t != m
           for n in (names or []) if n.startswith("_") and n != "__version__"]  # fmt: skip
    bad += [(m, t) for m, t, _ in IMPORTS if t.startswith("nesjax") and any(p.startswith("_") for p in t.split("."))
            and not t.endswith("__main__")]  # fmt: skip
    assert not bad


def test_outside_the_engine_only_its_exports_are_imported():
    exported = set(nesjax.engine.__all__)
    bad = []
    for m, t, names in IMPORTS:
        if _under(m, "nesjax.engine") or not _under(t, "nesjax.engine"):
            continue
        if t != "nesjax.engine":
            bad.append((m, t))  # a submodule of the engine
        else:
            bad += [(m, n) for n in names or [] if n not in exported]
    assert not bad


def _branches_on(names: set[str]):
    """(module, line) of every ``isinstance(..., <one of names> ...)`` in the package."""
    for path in sorted(ROOT.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance" and len(node.args) == 2:
                if names & {n.id for n in ast.walk(node.args[1]) if isinstance(n, ast.Name)}:
                    yield _module(path), node.lineno


def test_only_the_preset_and_the_cli_tell_params_from_a_system():
    """One model: a face turns the paper's ``Params`` into its ``System``
    (``nesjax.params.as_system``) and answers in the form given (``in_form_of``);
    nothing else branches on ``Params`` (the CLI reads the paper's flags or a file)."""
    found = list(_branches_on({"Params"}))
    assert any(m == "nesjax.params" for m, _ in found)  # the check sees the one that must exist
    assert [(m, line) for m, line in found if m != "nesjax.params" and not _under(m, "nesjax.cli")] == []


def _import_graph() -> dict[str, set[str]]:
    """{module: nesjax modules it imports} (lazy imports included; a submodule's import
    of its own package, which Python makes anyway, left out)."""
    modules = {_module(p) for p in ROOT.rglob("*.py")}

    def known(name: str) -> str:
        while name and name not in modules:
            name = name.rsplit(".", 1)[0] if "." in name else ""
        return name

    graph: dict[str, set[str]] = {m: set() for m in modules}
    for m, t, names in IMPORTS:
        if not t.startswith("nesjax"):
            continue
        targets = {f"{t}.{n}" for n in names or [] if f"{t}.{n}" in modules} | {known(t)}
        graph[m] |= {x for x in targets if x and x != m and not m.startswith(x + ".")}
    return graph


def test_no_import_circles():
    """No module reaches itself through nesjax imports, lazy ones included (Tarjan's
    strongly connected components of the import graph)."""
    graph = _import_graph()
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                circles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not circles


def test_the_engine_names_no_structure_class():
    """A structure says what the engine needs (``diagonal_mass``, its rows); the engine
    imports no structure class beyond the ``Structure`` interface."""
    bad = [(m, names) for m, t, names in IMPORTS if _under(m, "nesjax.engine") and t == "nesjax.physics.structures"
           and set(names or ["*"]) - {"Structure"}]  # fmt: skip
    assert not bad


def test_nothing_branches_on_a_scheme_class():
    """A scheme says how it steps (its substeps, its embedded step, ``advance``): the
    integrator and both adjoints step any ``Scheme`` through it, and no module asks
    which scheme it has."""
    assert not list(_branches_on({"Yoshida4", "Newmark"}))


def test_the_version_is_pyprojects():
    import tomllib

    from nesjax.version import __version__

    project = tomllib.loads((ROOT.parent / "pyproject.toml").read_text())["project"]
    assert nesjax.__version__ == __version__ == project["version"]


def test_physics_holds_no_presets_names():
    """The paper's name table lives with its preset (``nesjax.params``) and reaches
    physics through ``register_aliases``; physics itself names no paper parameter."""
    source = "\n".join(p.read_text() for p in sorted((ROOT / "physics").rglob("*.py")))
    for needle in ("PAPER_PATHS", "SHORTHANDS", '"A1"', '"alpha": "nes[0].alpha"', '"k1": "structure.k1"'):
        assert needle not in source, needle
    from nesjax.params import PAPER_PATHS
    from nesjax.physics import ALIASES

    assert all(ALIASES[name] == (path,) for name, path in PAPER_PATHS.items())


def test_a_registered_alias_resolves_on_every_system_with_its_leaves():
    import pytest

    from nesjax.physics.system import register_aliases, resolve

    register_aliases({"test_absorber_mass": ("nes[0].mass",)})
    register_aliases({"test_absorber_mass": ("nes[0].mass",)})  # the same again: fine
    lo = nesjax.System(structure=nesjax.Oscillator(mass=1.0, stiffness=1.0),
                       nes=[nesjax.NES(mass=0.05, alpha=1.0, damping=0.01, at="x")])  # fmt: skip
    assert resolve(lo, "test_absorber_mass") == ("nes[0].mass",)
    assert float(lo.replace(test_absorber_mass=0.1).nes[0].mass) == 0.1
    with pytest.raises(ValueError, match="already stands for"):
        register_aliases({"test_absorber_mass": ("nes[0].alpha",)})
    register_aliases({"test_absorber_damping": "nes[0].damping"})  # one path as a string
    assert resolve(lo, "test_absorber_damping") == ("nes[0].damping",)
    for bad in ({"": "nes[0].mass"}, {"x": ()}, {"x": [1.0]}, {3: "nes[0].mass"}, {"x": ("nes[0].mass", "")},
                {"x": None}, None):
        with pytest.raises(ValueError, match="register_aliases"):
            register_aliases(bad)
    with pytest.raises(ValueError, match="already stands for"):  # nothing of a refused table is kept
        register_aliases({"test_fresh_name": "nes[0].mass", "test_absorber_mass": "nes[0].alpha"})
    assert "test_fresh_name" not in nesjax.physics.ALIASES
    with pytest.raises(ValueError, match="unknown leaf 'test_absorber_mass'"):
        resolve(nesjax.System(structure=nesjax.Oscillator(mass=1.0, stiffness=1.0)), "test_absorber_mass")
