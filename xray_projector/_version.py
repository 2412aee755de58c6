"""The package version, in one place (the manifest's `version` is checked against it)."""

__version__ = "0.1.0"
