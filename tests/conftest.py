import os

os.environ.setdefault("RVDJAX_ENABLE_X64", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import rvdjax  # noqa: E402,F401
