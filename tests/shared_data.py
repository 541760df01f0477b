"""The project's shared/ folder (beside the checkout): the paper's table and spec.

A test that needs a file from it asks `shared_file`; where the file is missing the
test is skipped on a developer's machine and fails in CI (environment variable CI
set, as CI runs), so a CI run never passes by silently not checking the paper data.
"""

import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"


def in_ci(environ=None):
    value = (os.environ if environ is None else environ).get("CI", "")
    return value.strip().lower() not in ("", "0", "false", "no")


def shared_file(relpath, root=None, environ=None):
    """Path of shared/`relpath`; pytest.skip (locally) or pytest.fail (CI) if missing."""
    path = Path(SHARED if root is None else root) / relpath
    if not path.exists():
        msg = f"{path} is missing (the project's shared/ folder beside the checkout)"
        if in_ci(environ):
            pytest.fail(f"{msg}: CI must run the paper-data tests", pytrace=False)
        pytest.skip(msg)
    return path
