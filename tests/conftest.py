"""Fixtures shared by every test module live in :mod:`tests.fixtures` and load as pytest plugins."""

pytest_plugins = ["tests.fixtures.datasets", "tests.fixtures.threads"]
