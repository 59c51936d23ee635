"""Backends by name: the spec grammar (parsed once into a :class:`BackendSpec`), the registry of
installed backends and the factory (docs/architecture.md, 'Backend specs')."""

from topocli.backends.factory import (
    create_backend,
    effective_config,
    overrides_for,
    validate_params,
    validate_spec,
    wrapper_config,
)
from topocli.backends.registry import (
    ENTRY_POINT_GROUP,
    backend_card,
    backend_class,
    installed_backends,
    register,
    unregister,
)
from topocli.backends.spec import LABEL_CHARS, WRAPPERS, BackendSpec

__all__ = [
    "ENTRY_POINT_GROUP",
    "LABEL_CHARS",
    "WRAPPERS",
    "BackendSpec",
    "backend_card",
    "backend_class",
    "create_backend",
    "effective_config",
    "installed_backends",
    "overrides_for",
    "register",
    "unregister",
    "validate_params",
    "validate_spec",
    "wrapper_config",
]
