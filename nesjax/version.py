"""nesjax's version (one place: the package, the results' attributes and the CLI read it here;
kept equal to pyproject.toml's by a test)."""

__version__ = "0.1.0"
