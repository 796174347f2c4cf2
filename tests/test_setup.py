"""The test setup itself: Hypothesis is derandomised in CI, the dependency floors are the
versions the options need, and CI runs the README's test command in a fresh environment."""

import os
import re
import tomllib
from pathlib import Path

from hypothesis import settings

REPO = Path(__file__).resolve().parent.parent


def test_hypothesis_is_derandomised_in_ci():
    ci = settings.get_profile("ci")
    assert ci.derandomize and ci.database is None
    if os.environ.get("CI", "").lower() in ("true", "1"):
        assert settings.default.derandomize


def test_the_xdist_floor_has_the_options_the_suite_passes():
    """``--no-loadscope-reorder`` (``addopts``) appeared in pytest-xdist 3.8.0: a lower floor
    allows an install on which every run fails."""
    py = tomllib.loads((REPO / "pyproject.toml").read_text())
    addopts = py["tool"]["pytest"]["ini_options"]["addopts"]
    (spec,) = [d for d in py["project"]["optional-dependencies"]["dev"] if "pytest-xdist" in d]
    floor = tuple(int(x) for x in re.search(r">=([\d.]+)", spec).group(1).split("."))
    if "--no-loadscope-reorder" in addopts:
        assert floor >= (3, 8), spec


def test_ci_builds_a_fresh_environment_and_runs_the_readme_command_once():
    run = (REPO / ".ci" / "run").read_text()
    readme_cmd = 'pip install -e ".[dev]" && pytest -n 2 -q'
    assert readme_cmd in (REPO / "README.md").read_text()
    lines = [ln.strip() for ln in run.splitlines() if ln.strip() and not ln.startswith("#")]
    assert "python3 -m venv --clear .venv-ci" in lines
    assert lines.count(readme_cmd) == 1
    installs = [ln for ln in lines if re.search(r"pip install\b.*-e\b", ln)]
    assert installs == [readme_cmd]  # the checkout is installed once


def test_runtime_shape_checking_is_on(request):
    """With ``--jaxtyping-packages`` (pyproject's addopts) the annotated functions are
    checked at each call: a wrong shape is a type-check error, not a silent broadcast."""
    import jax.numpy as jnp
    import pytest

    from rvdjax.control import networks

    if not request.config.getoption("jaxtyping_packages"):
        pytest.skip("run without --jaxtyping-packages")
    with pytest.raises(TypeError, match="momentum_update"):  # [6] where [12] is annotated
        networks.momentum_update(jnp.ones(6), jnp.ones(6), jnp.ones(6), 0.5, 0.3)
    assert networks.momentum_update(jnp.ones(12), jnp.ones(12), jnp.ones(12), 0.5, 0.3).shape == (
        12,
    )
