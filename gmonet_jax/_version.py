"""The package's version (pyproject.toml's), in a module of its own so that ``api`` reads it without importing the
package's ``__init__`` (which loads ``api`` lazily)."""

__version__ = "0.1.0"
