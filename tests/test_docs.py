"""The documentation builds in strict mode (a broken reference, a docstring the API
reference cannot parse, a missing page fail here), and the README's Python snippets
run as plain scripts."""

import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert (tmp_path / "site" / "api" / "index.html").stat().st_size > 50_000


def _snippets():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_has_python_snippets():
    assert len(_snippets()) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(_snippets())))
@pytest.mark.slow
def test_readme_snippet_runs_as_a_plain_script(index, tmp_path):
    script = tmp_path / f"snippet{index}.py"
    script.write_text(_snippets()[index])
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]


HISTORY_WORDS = ("this round", "last session", "the issue", "goal met", "MODEL_NOTES", "old tree", "this tree",
                 "OLD_TREE", "this project's", "seed paper")  # fmt: skip


def _history_words(text: str) -> list[str]:
    """Phrases of how the code came to be, and commit hashes, found in a user's page."""
    found = [p for p in HISTORY_WORDS if p.lower() in text.lower()]
    for m in re.finditer(r"(?<![\w.])[0-9a-f]{7,40}(?![\w.])", text):
        if re.search("[a-f]", m.group(0)) and re.search("[0-9]", m.group(0)):
            found.append(m.group(0))
    return found


def test_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert not _history_words(text)
    commands = re.search(r"## Quickstart\n+```bash\n(.*?)```", text, flags=re.S).group(1).strip().splitlines()
    assert len(commands) == 2
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1].split("#")[0].strip() in ci  # CI runs the README's test command verbatim


def test_docs_pages_state_facts_not_history():
    """Every documentation page and every result file it includes says what the
    software does and how it was measured; history stays in CHANGELOG.md."""
    pages = [p for p in (ROOT / "docs").rglob("*.md") if p.name != "changelog.md"]
    assert len(pages) >= 10
    for page in pages:
        text = page.read_text()
        included = re.findall(r"<!-- include (\S+) -->", text)
        for name in included:
            text += (ROOT / name).read_text()
        assert not _history_words(text), (page.name, _history_words(text))


def _public_callables():
    """(name, object) for every public function, class and public method of a public
    class in ``nesjax.__all__``."""
    import inspect

    import nesjax

    for name in nesjax.__all__:
        obj = getattr(nesjax, name)
        if inspect.isclass(obj):
            yield name, obj
            for m, f in vars(obj).items():
                f = f.__func__ if isinstance(f, staticmethod | classmethod) else f
                if not m.startswith("_") and inspect.isfunction(f):
                    yield f"{name}.{m}", f
        elif callable(obj):
            yield name, obj


def test_public_api_docstrings_have_args_and_returns():
    """Every public callable is documented; one that takes arguments has an Args
    section, one annotated to return something has a Returns section."""
    import inspect

    problems = []
    for name, obj in _public_callables():
        doc = inspect.getdoc(obj) or ""
        if not doc:
            problems.append(f"{name}: no docstring")
            continue
        if not inspect.isfunction(obj):
            continue
        sig = inspect.signature(obj)
        if any(p not in ("self", "cls") for p in sig.parameters) and "Args:" not in doc:
            problems.append(f"{name}: no Args section")
        if sig.return_annotation not in (None, "None", inspect.Signature.empty) and "Returns:" not in doc:
            problems.append(f"{name}: no Returns section")
    assert not problems, "\n".join(problems)
    assert len(list(_public_callables())) > 100  # the walk reaches the methods


@pytest.mark.slow
def test_cluster_page_local_example_runs_as_written(tmp_path):
    """The "Running on a cluster" page's LocalCluster example, as a plain script."""
    pytest.importorskip("distributed")
    text = (ROOT / "docs" / "cluster.md").read_text()
    snippet = re.findall(r"```python\n(.*?)```", text, flags=re.S)[0]
    assert "local_cluster" in snippet and "efficiency_map" in snippet
    (tmp_path / "cluster_example.py").write_text(snippet)
    r = subprocess.run([sys.executable, "cluster_example.py"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert r.stdout.strip().endswith("2 workers")
    assert (tmp_path / "map-store" / "manifest.json").exists()
