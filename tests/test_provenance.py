"""The provenance that run dirs and exported policies record (op3mjx.provenance)."""

import platform
import subprocess
from pathlib import Path

import numpy as np
import pytest

from op3mjx import provenance

ROOT = Path(__file__).resolve().parent.parent


def test_git_commit_is_this_checkouts_head():
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    if not head:
        pytest.skip("not a git checkout")
    info = provenance.git_commit()
    assert info["commit"] == head and isinstance(info["dirty"], bool)


def test_package_versions_names_missing_packages_as_none():
    versions = provenance.package_versions(("numpy", "op3mjx-no-such-package"))
    assert versions == {"python": platform.python_version(), "numpy": np.__version__,
                        "op3mjx-no-such-package": None}
