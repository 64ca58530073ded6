"""saddlepath's version (equal to ``pyproject.toml``'s; results files record it)."""

__version__ = "0.1.0"
