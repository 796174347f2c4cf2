"""The runtime type checker of the suite (``--jaxtyping-packages`` in ``pyproject.toml``):
jaxtyping's import hook decorates every function of the listed packages with
``jaxtyped(typechecker=tests.typecheck.beartype_tower)``, so array shapes and dtypes are
checked at each call (at trace time under ``jit``). Beartype with PEP 484's implicit numeric
tower: an ``int`` is a valid ``float`` (as a type checker reads the annotation), which
beartype refuses by default. Imported by ``tests/__init__.py``, so that the hook's
``import tests`` finds it.
"""

from beartype import BeartypeConf, beartype

beartype_tower = beartype(conf=BeartypeConf(is_pep484_tower=True))
