"""The package version (also in pyproject.toml), recorded in every artefact topocli writes."""

__version__ = "0.1.0"
