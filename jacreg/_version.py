"""The package version, in a module of its own so that any module can import it.

``jacreg/__init__.py`` re-exports it; modules inside the package import it from
here, never from the package, which would be an import circle.
"""

__version__ = "0.1.0"
