# The suite's runtime type checker (tests/typecheck.py), importable as
# ``tests.typecheck.beartype_tower`` by jaxtyping's import hook before rvdjax is imported.
from tests import typecheck  # noqa: F401
