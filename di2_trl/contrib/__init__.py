"""Adapters that put third-party modules into a component slot (optional dependencies, imported lazily)."""
