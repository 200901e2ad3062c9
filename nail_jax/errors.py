"""Error types with messages that name the problem, the value found, and the fix."""


class NailError(ValueError):
    """Base class of nail_jax's input errors (a ValueError, so generic handlers still catch it)."""


class DatasetError(NailError):
    """A dataset file or array that cannot be used as given."""


class ConfigError(NailError):
    """An invalid algorithm name, environment name, or hyperparameter."""


def describe(field: str, expected: str, found, fix: str) -> str:
    """The one format of every error message: what `field` should be, what was found, and the fix."""
    return f"{field}: expected {expected}, found {found}. Fix: {fix}"
